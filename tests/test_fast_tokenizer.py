"""The offline FAST action tokenizer: round trip within the rounding bound, compression, files, LeRobot's
pi0-FAST decoder, the fit CLI on a made dataset."""

from __future__ import annotations

import json
import logging
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.fft import dct, idct

from lerobot_vla_ext.backbones.fast_tokenizer import CONFIG_NAME, FASTActionTokenizer
from lerobot_vla_ext.checks import ConfigError


def smooth_chunks(n: int = 400, horizon: int = 10, dim: int = 4, seed: int = 0) -> np.ndarray:
    """Normalized-looking action chunks: slow sinusoids per dimension, in [-1, 1]."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    return np.sin(2 * np.pi * (t * rng.uniform(0.1, 0.8, (n, 1, dim)) + rng.uniform(0, 1, (n, 1, dim))))


@pytest.fixture(scope="module")
def fitted():
    chunks = smooth_chunks()
    return FASTActionTokenizer.fit(chunks[:300], scale=10.0, vocab_size=256), chunks


def test_round_trip_is_the_rounding_of_the_dct_and_within_its_bound(fitted):
    tokenizer, chunks = fitted
    held_out = chunks[300:]  # not fitted on; inside the fitted coefficient range
    decoded = tokenizer.decode(tokenizer(held_out))
    expected = idct(np.around(dct(held_out, axis=1, norm="ortho") * 10.0) / 10.0, axis=1, norm="ortho")
    np.testing.assert_allclose(decoded, expected, atol=1e-12)  # the only loss is step 2's rounding
    assert np.abs(decoded - held_out).max() <= tokenizer.rounding_bound() == pytest.approx(np.sqrt(10) * 0.05)
    assert tokenizer.clipped_coefficients == 0


def test_bpe_compresses_smooth_chunks(fitted):
    tokenizer, chunks = fitted
    lengths = [len(t) for t in tokenizer(chunks[300:])]
    assert np.mean(lengths) < 0.75 * 10 * 4  # fewer tokens than the 40 coefficients
    assert max(max(t) for t in tokenizer(chunks)) < 256  # ids within the vocabulary


def test_saved_as_plain_files_and_loaded_by_path_or_hub_repo_id(fitted, tmp_path, monkeypatch):
    import huggingface_hub.constants
    from hub_fixtures import in_hub_cache

    tokenizer, chunks = fitted
    folder = tokenizer.save_pretrained(tmp_path / "fast")
    assert sorted(p.name for p in folder.iterdir()) == [CONFIG_NAME, "tokenizer.json", "tokenizer_config.json"]
    for path in folder.iterdir():
        json.loads(path.read_text())  # JSON only: nothing pickled, nothing executable
    by_path = FASTActionTokenizer.from_pretrained(folder)
    assert by_path(chunks) == tokenizer(chunks) and by_path.config_dict() == tokenizer.config_dict()
    in_hub_cache(folder, tmp_path / "hub", "someone/fast_mw")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hub"))  # offline (conftest)
    assert FASTActionTokenizer.from_pretrained("someone/fast_mw")(chunks) == tokenizer(chunks)
    (folder / CONFIG_NAME).unlink()
    with pytest.raises(FileNotFoundError, match="so it is not a FAST tokenizer"):
        FASTActionTokenizer.from_pretrained(folder)


def test_lerobots_pi0_fast_decoder_decodes_our_tokens(fitted):
    """LeRobot's PI0FastPolicy.decode_actions_with_fast reads `bpe_tokenizer.decode`, `min_token` and `scale`
    of the physical-intelligence processor; ours answers to the same names with the same meaning."""
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy

    tokenizer, chunks = fitted
    tokens = tokenizer(chunks[:8])
    lerobot = PI0FastPolicy.decode_actions_with_fast(
        SimpleNamespace(action_tokenizer=tokenizer), [torch.tensor(t) for t in tokens], time_horizon=10, action_dim=4
    )
    np.testing.assert_allclose(lerobot, tokenizer.decode(tokens), atol=1e-12)


def test_out_of_range_coefficients_are_clipped_counted_and_logged(caplog):
    tokenizer = FASTActionTokenizer.fit(smooth_chunks(50), scale=10.0, vocab_size=256)
    with caplog.at_level(logging.WARNING):
        decoded = tokenizer.decode(tokenizer(np.full((1, 10, 4), 5.0)))  # far outside the fitted [-1, 1]
    assert tokenizer.clipped_coefficients > 0 and "outside the fitted range" in caplog.text
    assert np.abs(decoded).max() < 5.0


def test_bad_input_is_refused_with_the_fix():
    with pytest.raises(ConfigError, match="`--vocab_size` 8 is smaller than the .* distinct coefficient values"):
        FASTActionTokenizer.fit(smooth_chunks(50), vocab_size=8)
    with pytest.raises(ValueError, match=r"must be \(H, D\) or \(batch, H, D\)"):
        FASTActionTokenizer.fit(np.zeros(5))
    tokenizer = FASTActionTokenizer.fit(smooth_chunks(50), vocab_size=256)
    with pytest.raises(ValueError, match="decodes to 3 coefficients, not time_horizon x action_dim = 10 x 4"):
        tokenizer.decode([[0, 1, 2]])  # three symbols


def test_fit_cli_on_a_made_dataset(metaworld_dataset, tmp_path):
    from lerobot_vla_ext.tools.fast_tokenizer_cli import main

    out = tmp_path / "fast"
    args = [f"--dataset.root={metaworld_dataset.root}", "--chunk_size=5", "--vocab_size=512", f"--output_dir={out}"]
    assert main(args) == 0
    report = json.loads((out / "fit_report.json").read_text())
    assert report["round_trip_max_abs_error"] <= report["round_trip_bound"] == pytest.approx(np.sqrt(5) * 0.05)
    assert report["coefficients_per_chunk"] == 5 * 4 and report["tokens_per_chunk_mean"] > 0
    loaded = FASTActionTokenizer.from_pretrained(out)
    assert loaded.normalization == "QUANTILES" and (loaded.time_horizon, loaded.action_dim) == (5, 4)
    with pytest.raises(SystemExit):
        main([*args, "--chunk_size=0"])


def test_fit_cli_never_replaces_a_folder_silently(metaworld_dataset, tmp_path, capsys):
    from conftest import writer_running

    from lerobot_vla_ext.tools.fast_tokenizer_cli import main

    out = tmp_path / "fast"
    args = [f"--dataset.root={metaworld_dataset.root}", "--chunk_size=5", "--vocab_size=512", f"--output_dir={out}"]
    out.mkdir()
    (out / "tokenizer.json").write_text("the user's")
    with pytest.raises(SystemExit) as refused:  # an existing folder, without --overwrite
        main(args)
    assert refused.value.code == 2 and "already exists; pass --overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 2  # not a tokenizer folder of ours: kept even with --overwrite
    assert "Refusing to replace --output_dir" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["tokenizer.json"]
    assert (out / "tokenizer.json").read_text() == "the user's"
    (out / "tokenizer.json").unlink()
    out.rmdir()
    with writer_running(out, "lerobot-vla-fast-tokenizer") as pid:  # a fit into the same folder is running
        assert main(args) == 2
    assert f"Another lerobot-vla-fast-tokenizer (pid {pid}) is writing" in capsys.readouterr().err
    assert not out.exists()
    assert main(args) == 0
    assert main([*args, "--overwrite", "--scale=20"]) == 0  # ours: replaced, as a whole
    assert FASTActionTokenizer.from_pretrained(out).scale == 20.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fast"]  # no staging folder or lock left


def reference_tokens(folder, chunks) -> list[list[int]]:
    """What Physical Intelligence's processor computes from its files, written out with `tokenizers` alone
    (not the transformers wrapper our class uses): DCT over time, scale, round, row-major flatten, minus
    min_token, clipped at 0 from below only, one character per value, the BPE model's ids."""
    from tokenizers import Tokenizer

    config = json.loads((folder / "processor_config.json").read_text())
    bpe = Tokenizer.from_file(str(folder / "tokenizer.json"))
    coefficients = np.around(dct(np.asarray(chunks, np.float64), axis=1, norm="ortho") * config["scale"])
    symbols = np.maximum(coefficients.reshape(len(coefficients), -1) - config["min_token"], 0).astype(int)
    return [bpe.encode("".join(map(chr, row))).ids for row in symbols]


@pytest.fixture(scope="module")
def universal(tmp_path_factory):
    from hub_fixtures import universal_fast_tokenizer

    return universal_fast_tokenizer(tmp_path_factory.mktemp("pi") / "fast", smooth_chunks(300))


def test_physical_intelligences_tokenizer_loads_from_its_hub_files_and_tokenizes_as_its_processor(
    universal, tmp_path, monkeypatch
):
    import sys

    import huggingface_hub.constants
    from hub_fixtures import in_hub_cache
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy

    from lerobot_vla_ext.backbones.fast_tokenizer import UNIVERSAL_FAST

    in_hub_cache(universal, tmp_path / "hub", UNIVERSAL_FAST)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hub"))  # offline (conftest)
    tokenizer = FASTActionTokenizer.from_pretrained(UNIVERSAL_FAST)
    assert tokenizer.layout == "universal" and tokenizer.normalization == "QUANTILES"
    assert "processing_action_tokenizer" not in sys.modules  # its remote code never ran (it raises)
    held_out = smooth_chunks(20, seed=1)
    beyond = np.concatenate([held_out[:2] * 3.0, held_out[:2] - 2.0])  # coefficients past both ends of its range
    for chunks in (held_out, beyond):
        assert tokenizer(chunks) == reference_tokens(universal, chunks)
    assert tokenizer.clipped_coefficients > 0  # the ones below min_token, clipped as the processor clips them
    tokens = tokenizer(held_out)
    decoded = tokenizer.decode(tokens, time_horizon=10, action_dim=4)
    assert np.abs(decoded - held_out).max() <= tokenizer.rounding_bound(10)
    lerobot = PI0FastPolicy.decode_actions_with_fast(
        SimpleNamespace(action_tokenizer=tokenizer), [torch.tensor(t) for t in tokens], time_horizon=10, action_dim=4
    )
    np.testing.assert_allclose(lerobot, decoded, atol=1e-12)


def test_a_saved_copy_of_the_universal_tokenizer_keeps_its_layout_without_the_code_pointer(universal, tmp_path):
    tokenizer = FASTActionTokenizer.from_pretrained(universal)
    copy = tokenizer.save_pretrained(tmp_path / "copy")
    names = sorted(p.name for p in copy.iterdir())
    assert "processor_config.json" in names and CONFIG_NAME not in names and not any(n.endswith(".py") for n in names)
    saved = json.loads((copy / "processor_config.json").read_text())
    assert "auto_map" not in saved and saved["min_token"] == tokenizer.min_token
    chunks = smooth_chunks(20, seed=2)
    assert FASTActionTokenizer.from_pretrained(copy)(chunks) == reference_tokens(universal, chunks)
    (copy / "processor_config.json").write_text(json.dumps({**saved, "processor_class": "SomethingElse"}))
    with pytest.raises(ValueError, match="processor_class 'SomethingElse', expected 'UniversalActionProcessor'"):
        FASTActionTokenizer.from_pretrained(copy)
