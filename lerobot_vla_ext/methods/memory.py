"""MVP's episodic memory (paper: OpenReview Yz2DnYBJXd, eqs. 7-9; appendix A.3).

    f_t = LLM(l, AP(f_o,t-K), f_a,t-K, AP(f_o,t-K+1), f_a,t-K+1, ..., AP(f_o,t-1), f_a,t-1, f_o,t, c)    eq. 9

l: language tokens; f_o: visual tokens (eq. 6), adaptively pooled (AP) for past frames, full for the current
frame; f_a: one token per past action (eq. 7); c: an appended cognition token whose last hidden state is
f_t. With a stride s the past frames and actions are those at t - sK, ..., t - s. Padded history (before
the episode start, or not yet seen at inference) is masked out of attention: its content has no effect.

Training takes the history from LeRobot's delta indices (`history_indices`); inference keeps a
`HistoryBuffer` per env of pooled past frames and the actions actually executed, so each step encodes only
the new frame.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Token segments, for masks and the attention analysis.
LANGUAGE, PAST_FRAME, PAST_ACTION, CURRENT, COGNITION = range(5)
SEGMENT_NAMES = {LANGUAGE: "language", PAST_FRAME: "past frames", PAST_ACTION: "past actions",
                 CURRENT: "current frame", COGNITION: "cognition"}  # fmt: skip


def history_indices(length: int, stride: int) -> list[int]:
    """Frame offsets of the history, oldest first: [-s K, ..., -s] (empty for K = 0)."""
    return [-stride * k for k in range(length, 0, -1)]


def interleave(
    language: Tensor,
    language_mask: Tensor,
    past_frames: Tensor,
    past_actions: Tensor,
    history_mask: Tensor,
    current: Tensor,
    cognition: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. 9's sequence.

    language (B, L, D), language_mask (B, L); past_frames (B, K, P, D) pooled; past_actions (B, K, D);
    history_mask (B, K) True for real history steps; current (B, T, D); cognition (D,).
    Returns embeddings (B, S, D), attention mask (B, S) and segment ids (S,) with S = L + K (P + 1) + T + 1.
    """
    batch, steps, pooled, dim = past_frames.shape
    history = torch.cat([past_frames, past_actions[:, :, None]], dim=2).reshape(batch, steps * (pooled + 1), dim)
    history_tokens_mask = history_mask[:, :, None].expand(batch, steps, pooled + 1).reshape(batch, -1)
    embeddings = torch.cat([language, history, current, cognition.expand(batch, 1, dim)], dim=1)
    ones = torch.ones(batch, current.shape[1] + 1, dtype=torch.bool, device=current.device)
    mask = torch.cat([language_mask.bool(), history_tokens_mask, ones], dim=1)
    step_segments = torch.tensor([PAST_FRAME] * pooled + [PAST_ACTION], device=current.device).repeat(steps)
    segments = torch.cat([
        torch.full((language.shape[1],), LANGUAGE, device=current.device),
        step_segments,
        torch.full((current.shape[1],), CURRENT, device=current.device),
        torch.tensor([COGNITION], device=current.device),
    ])  # fmt: skip
    return embeddings, mask, segments


def shorter_history(history_mask: Tensor, probability: float, generator: torch.Generator | None = None) -> Tensor:
    """Appendix A.3: with `probability` per sample, keep only the last l history steps, l ~ U{1, ..., K - 1}."""
    batch, steps = history_mask.shape
    if steps < 2 or probability <= 0:
        return history_mask
    device = history_mask.device
    shorten = torch.rand(batch, generator=generator, device=device) < probability
    keep = torch.randint(1, steps, (batch,), generator=generator, device=device)  # l in 1..K-1
    recent = torch.arange(steps, device=device)[None] >= (steps - keep)[:, None]  # the last l steps
    return history_mask & (recent | ~shorten[:, None])


class HistoryBuffer:
    """Per-env ring of the last s K steps' pooled frames (P, D) and executed actions (A,), newest last.

    `push` after each executed step; `history()` gives the entries at t - sK, ..., t - s with their mask
    (False where the env has not been that many steps yet). `reset()` forgets everything.
    """

    def __init__(self, length: int, stride: int = 1):
        self.length, self.stride = length, stride
        self.capacity = length * stride
        self.reset()

    def reset(self) -> None:
        self.frames: Tensor | None = None  # (B, C, P, D)
        self.actions: Tensor | None = None  # (B, C, A)
        self.valid: Tensor | None = None  # (B, C)

    def push(self, frame: Tensor, action: Tensor) -> None:
        if self.capacity == 0:
            return
        if self.frames is None or self.frames.shape[0] != frame.shape[0]:
            batch = frame.shape[0]
            self.frames = frame.new_zeros(batch, self.capacity, *frame.shape[1:])
            self.actions = action.new_zeros(batch, self.capacity, *action.shape[1:])
            self.valid = torch.zeros(batch, self.capacity, dtype=torch.bool, device=frame.device)
        self.frames = torch.cat([self.frames[:, 1:], frame[:, None].to(self.frames.dtype)], dim=1)
        self.actions = torch.cat([self.actions[:, 1:], action[:, None].to(self.actions.dtype)], dim=1)
        self.valid = torch.cat([self.valid[:, 1:], self.valid.new_ones(self.valid.shape[0], 1)], dim=1)

    def history(self, batch: int, frame_shape: tuple[int, ...], action_dim: int, device, dtype):
        """(frames (B, K, P, D), actions (B, K, A), mask (B, K)); zeros and False when empty."""
        if self.frames is None:
            return (
                torch.zeros(batch, self.length, *frame_shape, device=device, dtype=dtype),
                torch.zeros(batch, self.length, action_dim, device=device, dtype=dtype),
                torch.zeros(batch, self.length, dtype=torch.bool, device=device),
            )
        positions = [self.capacity + offset for offset in history_indices(self.length, self.stride)]
        return self.frames[:, positions], self.actions[:, positions], self.valid[:, positions]
