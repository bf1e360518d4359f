"""An offline FAST action tokenizer (Pertsch et al. 2025, "FAST: Efficient Action Tokenization for VLAs").

FAST turns a normalized action chunk a (H steps x D dims) into a few discrete tokens:

    1. per-dimension DCT over time:    C = dct(a, axis=0, norm="ortho")     (scipy), H x D coefficients
    2. scale and round:                 Q = round(C * scale)                  (integers; most high frequencies 0)
    3. flatten low frequency first:     Q[0, :], Q[1, :], ...                 (row-major over H x D)
    4. byte-pair encoding:              each integer q is the symbol chr(q - min_token); a BPE model trained on
                                        the dataset's chunks (the `tokenizers` trainer) merges frequent runs

Decoding inverts 4-1 (`idct(Q / scale)`); the only loss is step 2's rounding: per dimension, the L2 error
over the chunk is at most sqrt(H) * 0.5 / scale (the DCT is orthonormal), so any single action is off by at
most that much.

The interface is that of Physical Intelligence's `physical-intelligence/fast` processor, which LeRobot's
pi0-FAST calls (`tokenizer(chunk)` -> token lists, `tokenizer.decode(tokens, time_horizon=, action_dim=)`,
and the attributes `bpe_tokenizer`, `scale`, `min_token`, `vocab_size` its decoder reads), so that
processor and this one are interchangeable. Two layouts of files load, neither running code from the folder
or repo:

- ours (`layout="lerobot_vla_ext"`): fitted here (`fit`, `lerobot-vla-fast-tokenizer`), saved as
  `tokenizer.json` (the BPE model, `tokenizers`' format) and `fast_tokenizer_config.json` (scale, min_token,
  the fitted alphabet, horizon, dimension and normalization). Coefficients outside the fitted alphabet are
  clipped into it.
- Physical Intelligence's universal tokenizer (`layout="universal"`, FAST+ of the FAST paper, the repo
  `physical-intelligence/fast` that openpi's and LeRobot's pi0-FAST load): a ByteLevel BPE `tokenizer.json`
  and `processor_config.json` (`processor_class` "UniversalActionProcessor", scale, min_token, vocab_size).
  Its Python file (`processing_action_tokenizer.py`, remote code) is neither downloaded nor read: the
  algorithm above is ours, with that processor's two conventions, so the same files give the same tokens:
  coefficients are clipped from below only (at `min_token`), and the BPE model is called with its defaults.
  It was fitted on actions normalized by their 1st / 99th quantiles to [-1, 1] (as the FAST paper
  normalizes), which `normalization` records.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct

from lerobot_vla_ext.checks import ConfigError, check_number, hub_errors, hub_failure, local_or_repo_id
from lerobot_vla_ext.io import write_text_atomic

CONFIG_NAME = "fast_tokenizer_config.json"
FORMAT = "lerobot_vla_ext/fast-action-tokenizer/v1"
UNIVERSAL_CONFIG_NAME = "processor_config.json"  # Physical Intelligence's universal FAST tokenizer
UNIVERSAL_PROCESSOR_CLASS = "UniversalActionProcessor"
UNIVERSAL_FAST = "physical-intelligence/fast"
LAYOUTS = ("lerobot_vla_ext", "universal")


def _as_chunks(action_chunk) -> np.ndarray:
    """(B, H, D) float64 from a (H, D) or (B, H, D) array or tensor."""
    chunks = np.asarray(action_chunk.detach().cpu() if hasattr(action_chunk, "detach") else action_chunk, np.float64)
    if chunks.ndim == 2:
        chunks = chunks[None]
    if chunks.ndim != 3:
        raise ValueError(f"An action chunk must be (H, D) or (batch, H, D); got shape {chunks.shape}.")
    return chunks


def dct_coefficients(chunks, scale: float) -> np.ndarray:
    """FAST's steps 1-2: round(dct(chunk, axis=time, norm="ortho") * scale) as int64, (B, H, D)."""
    return np.around(dct(_as_chunks(chunks), axis=1, norm="ortho") * scale).astype(np.int64)


class FASTActionTokenizer:
    """FAST: DCT + scaling + rounding + BPE of normalized action chunks (module docstring).

    bpe_tokenizer: a `transformers.PreTrainedTokenizerFast` over the symbols chr(0) .. chr(alphabet - 1).
    min_token: the smallest rounded coefficient of the fitting data; symbol k stands for k + min_token.
    Coefficients outside the fitted range [min_token, min_token + alphabet - 1] are clipped to it when
    encoding (the decoded action then differs from the input by more than the rounding bound);
    `clipped_coefficients` counts them and the first clip is logged. With `layout="universal"` (Physical
    Intelligence's files, module docstring) only coefficients below `min_token` are clipped, as its processor
    does, and `universal_config` keeps its processor_config.json as read.
    """

    def __init__(self, bpe_tokenizer, scale: float = 10.0, vocab_size: int = 1024, min_token: int = 0, *,
                 alphabet_size: int | None = None, time_horizon: int | None = None, action_dim: int | None = None,
                 normalization: str | None = None, layout: str = "lerobot_vla_ext",
                 universal_config: dict | None = None):  # fmt: skip
        check_number("scale", scale, 1e-6)
        if layout not in LAYOUTS:
            raise ValueError(f"layout {layout!r} is not one of {LAYOUTS}.")
        self.layout = layout
        self.universal_config = universal_config
        self.bpe_tokenizer = bpe_tokenizer
        self.scale = float(scale)
        self.vocab_size = int(vocab_size)
        self.min_token = int(min_token)
        self.alphabet_size = int(alphabet_size or len(bpe_tokenizer))
        self.time_horizon = time_horizon
        self.action_dim = action_dim
        self.normalization = normalization  # how the fitted chunks were normalized (recorded, for checks)
        self.clipped_coefficients = 0

    # --- encode / decode ---------------------------------------------------------------------------------
    def __call__(self, action_chunk) -> list[list[int]]:
        """Token ids of each chunk of `action_chunk` ((H, D) or (B, H, D), normalized as the fitting data)."""
        coefficients = dct_coefficients(action_chunk, self.scale)
        _, self.time_horizon, self.action_dim = coefficients.shape
        symbols = coefficients.reshape(len(coefficients), -1) - self.min_token
        if self.layout == "universal":  # Physical Intelligence's processor: max(symbol, 0), the model's defaults
            if (symbols < 0).any() and not self.clipped_coefficients:
                logging.warning("FAST tokenizer: DCT coefficient(s) below min_token %d were clipped to it.",
                                self.min_token)  # fmt: skip
            self.clipped_coefficients += int((symbols < 0).sum())
            texts = ["".join(map(chr, row)) for row in np.maximum(symbols, 0).tolist()]
            return [self.bpe_tokenizer(text)["input_ids"] for text in texts]
        clipped = int(((symbols < 0) | (symbols >= self.alphabet_size)).sum())
        if clipped:
            if not self.clipped_coefficients:
                logging.warning(
                    "FAST tokenizer: %d DCT coefficient(s) outside the fitted range [%d, %d] were clipped; refit "
                    "the tokenizer on data that covers these actions (lerobot-vla-fast-tokenizer).",
                    clipped, self.min_token, self.min_token + self.alphabet_size - 1,
                )  # fmt: skip
            self.clipped_coefficients += clipped
        symbols = np.clip(symbols, 0, self.alphabet_size - 1)
        texts = ["".join(map(chr, row)) for row in symbols.tolist()]
        return [self.bpe_tokenizer(text, add_special_tokens=False)["input_ids"] for text in texts]

    def decode(self, tokens, *, time_horizon: int | None = None, action_dim: int | None = None) -> np.ndarray:
        """(B, H, D) actions of token lists `tokens` (one list per chunk). H and D default to the last encoded
        (or fitted) chunk's; a token list that does not decode to H x D coefficients is an error."""
        time_horizon = time_horizon or self.time_horizon
        action_dim = action_dim or self.action_dim
        if time_horizon is None or action_dim is None:
            raise ValueError("decode needs time_horizon and action_dim (nothing was encoded or fitted yet).")
        chunks = []
        for i, ids in enumerate(tokens):
            text = self.bpe_tokenizer.decode(list(ids), skip_special_tokens=self.layout != "universal")
            coefficients = np.array([ord(c) for c in text], dtype=np.float64) + self.min_token
            if coefficients.size != time_horizon * action_dim:
                raise ValueError(f"Token list {i} decodes to {coefficients.size} coefficients, not time_horizon x "
                                 f"action_dim = {time_horizon} x {action_dim}.")  # fmt: skip
            chunks.append(idct(coefficients.reshape(time_horizon, action_dim) / self.scale, axis=0, norm="ortho"))
        return np.stack(chunks) if chunks else np.zeros((0, time_horizon, action_dim))

    def rounding_bound(self, time_horizon: int | None = None) -> float:
        """The largest error decode(encode(a)) can make on one action value: sqrt(H) * 0.5 / scale."""
        return float(np.sqrt(time_horizon or self.time_horizon) * 0.5 / self.scale)

    # --- fitting -------------------------------------------------------------------------------------------
    @classmethod
    def fit(cls, chunks, scale: float = 10.0, vocab_size: int = 1024, *, min_frequency: int = 2,
            normalization: str | None = None) -> FASTActionTokenizer:  # fmt: skip
        """A tokenizer fitted on normalized action chunks (N, H, D): the BPE model is trained on their symbol
        strings with every symbol from the smallest to the largest rounded coefficient in its alphabet, so any
        coefficient in that range encodes. `vocab_size` counts the alphabet, as the `tokenizers` trainer does."""
        from tokenizers import Tokenizer, decoders, models, trainers
        from transformers import PreTrainedTokenizerFast

        check_number("--scale", scale, 1e-6)
        check_number("--vocab_size", vocab_size, 2, integer=True)
        coefficients = dct_coefficients(chunks, scale)
        if coefficients.shape[0] == 0:
            raise ValueError("fit needs at least one action chunk.")
        flat = coefficients.reshape(len(coefficients), -1)
        min_token, max_token = int(flat.min()), int(flat.max())
        alphabet = max_token - min_token + 1
        if alphabet > vocab_size:
            raise ConfigError(
                f"`--vocab_size` {vocab_size} is smaller than the {alphabet} distinct coefficient values "
                f"({min_token} .. {max_token}) at `--scale` {scale}: raise vocab_size to at least {alphabet} or lower "
                "scale (coarser rounding)."
            )
        bpe = Tokenizer(models.BPE())
        bpe.decoder = decoders.Fuse()  # symbols joined as they are (no spaces between tokens)
        symbols = [chr(i) for i in range(alphabet)]
        trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=min_frequency, show_progress=False,
                                      initial_alphabet=symbols, special_tokens=[])  # fmt: skip
        bpe.train_from_iterator(("".join(map(chr, row)) for row in (flat - min_token).tolist()), trainer=trainer)
        wrapped = PreTrainedTokenizerFast(tokenizer_object=bpe, clean_up_tokenization_spaces=False)
        _, time_horizon, action_dim = coefficients.shape
        return cls(wrapped, scale, vocab_size, min_token, alphabet_size=alphabet, time_horizon=time_horizon,
                   action_dim=action_dim, normalization=normalization)  # fmt: skip

    # --- files ---------------------------------------------------------------------------------------------
    def config_dict(self) -> dict:
        return {"format": FORMAT, "scale": self.scale, "vocab_size": self.vocab_size, "min_token": self.min_token,
                "alphabet_size": self.alphabet_size, "time_horizon": self.time_horizon,
                "action_dim": self.action_dim, "normalization": self.normalization}  # fmt: skip

    def save_pretrained(self, folder: str | Path) -> Path:
        """tokenizer.json (and transformers' tokenizer_config.json) plus fast_tokenizer_config.json in `folder`;
        a universal tokenizer keeps its own layout: its processor_config.json as read, less `auto_map` (the
        pointer to its remote code, which is not copied)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.bpe_tokenizer.save_pretrained(str(folder))
        if self.layout == "universal":
            config = {k: v for k, v in self.universal_config.items() if k != "auto_map"}
            write_text_atomic(folder / UNIVERSAL_CONFIG_NAME, json.dumps(config, indent=2) + "\n")
        else:
            write_text_atomic(folder / CONFIG_NAME, json.dumps(self.config_dict(), indent=2) + "\n")
        return folder

    @classmethod
    def from_pretrained(
        cls, name_or_path: str | Path, flag: str = "--policy.action_tokenizer_name"
    ) -> FASTActionTokenizer:
        """A tokenizer saved by `save_pretrained`, or Physical Intelligence's universal one (`UNIVERSAL_FAST`):
        a local folder, or a hub repo id holding those files (downloaded into the hub cache, or read from it
        with HF_HUB_OFFLINE=1); a path-like name that does not exist is refused before any hub lookup (errors
        name `flag`). JSON files only are downloaded and read: nothing executable is loaded."""
        from transformers import PreTrainedTokenizerFast

        folder = local_or_repo_id(name_or_path, flag)
        if isinstance(folder, str):
            from huggingface_hub import snapshot_download

            try:
                folder = Path(snapshot_download(folder, allow_patterns=["*.json"]))
            except hub_errors() as error:
                raise hub_failure(flag, str(name_or_path), error) from None
        config_file = folder / CONFIG_NAME
        if not config_file.is_file() and (folder / UNIVERSAL_CONFIG_NAME).is_file():
            return cls._universal(folder, name_or_path)
        if not config_file.is_file():
            raise FileNotFoundError(
                f"{name_or_path}: neither {CONFIG_NAME} (ours) nor {UNIVERSAL_CONFIG_NAME} (Physical Intelligence's, "
                f"{UNIVERSAL_FAST}), so it is not a FAST tokenizer."
            )
        config = json.loads(config_file.read_text())
        if config.get("format") != FORMAT:
            raise ValueError(f"{config_file}: format {config.get('format')!r}, expected {FORMAT!r}.")
        bpe = PreTrainedTokenizerFast(tokenizer_file=str(folder / "tokenizer.json"), clean_up_tokenization_spaces=False)
        return cls(bpe, config["scale"], config["vocab_size"], config["min_token"],
                   alphabet_size=config["alphabet_size"], time_horizon=config["time_horizon"],
                   action_dim=config["action_dim"], normalization=config.get("normalization"))  # fmt: skip

    @classmethod
    def _universal(cls, folder: Path, name_or_path) -> FASTActionTokenizer:
        """Physical Intelligence's layout: processor_config.json + the ByteLevel BPE tokenizer.json."""
        from transformers import PreTrainedTokenizerFast

        config_file = folder / UNIVERSAL_CONFIG_NAME
        config = json.loads(config_file.read_text())
        if config.get("processor_class") != UNIVERSAL_PROCESSOR_CLASS:
            raise ValueError(f"{config_file}: processor_class {config.get('processor_class')!r}, expected "
                             f"{UNIVERSAL_PROCESSOR_CLASS!r} (Physical Intelligence's FAST tokenizer).")  # fmt: skip
        missing = [key for key in ("scale", "min_token", "vocab_size") if key not in config]
        if missing or not (folder / "tokenizer.json").is_file():
            raise ValueError(
                f"{name_or_path}: a universal FAST tokenizer needs tokenizer.json and scale, min_token and "
                f"vocab_size in {UNIVERSAL_CONFIG_NAME}; missing: {missing or ['tokenizer.json']}."
            )
        bpe = PreTrainedTokenizerFast(tokenizer_file=str(folder / "tokenizer.json"), clean_up_tokenization_spaces=False)
        return cls(bpe, config["scale"], config["vocab_size"], config["min_token"],
                   time_horizon=config.get("time_horizon"), action_dim=config.get("action_dim"),
                   normalization="QUANTILES", layout="universal", universal_config=config)  # fmt: skip


def load_action_tokenizer(name_or_path: str | None) -> FASTActionTokenizer:
    """Our FAST tokenizer by folder or hub repo id (`--policy.action_tokenizer_name` of vla_ext_pi0fast)."""
    if not name_or_path:
        raise ConfigError(
            "`--policy.action_tokenizer_name` is not set: fit a FAST tokenizer on your dataset with "
            "`lerobot-vla-fast-tokenizer --dataset.repo_id=... --chunk_size=<policy.chunk_size> --output_dir=<dir>` "
            "and pass that folder (or the hub repo you pushed it to)."
        )
    return FASTActionTokenizer.from_pretrained(name_or_path)
