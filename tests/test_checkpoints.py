"""Checkpoints: our own safetensors files, and refusing pickled code in upstream .pth files."""

from __future__ import annotations

import copy
import json
import os
import pickle
import warnings
from pathlib import Path

import pytest
import torch

from flownav_minimal import model as M
from flownav_minimal import weights as W
from flownav_minimal.model import FlowNav, FlowNavConfig
from flownav_minimal.weights import load_checkpoint, load_flownav, save_checkpoint

from .conftest import write_tiny_depth_anything


def _outputs(model: FlowNav) -> tuple[torch.Tensor, ...]:
    """cond, distance and samples for fixed inputs and noise."""
    g = torch.Generator().manual_seed(0)
    w, h = model.config.image_size
    obs = torch.randn(2, 3 * (model.config.context_size + 1), h, w, generator=g)
    goal = torch.randn(2, 3, h, w, generator=g)
    noise = torch.randn(2, 3, model.config.len_traj_pred, 2, generator=g)
    with torch.no_grad():
        cond = model.encode(obs, goal, torch.tensor([False, True]))
        samples = model.sample(cond, num_samples=3, steps=2, noise=noise,
                               generator=torch.Generator().manual_seed(1))
        return cond, model.distance(cond), samples


def _same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _files(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


@pytest.fixture
def flownav(model_factory) -> FlowNav:
    return model_factory("tiny", objective="cfm", use_depth=True)


def test_round_trip_gives_identical_outputs(tmp_path, flownav):
    path = save_checkpoint(tmp_path / "ckpt.safetensors", flownav)
    assert path == tmp_path / "ckpt.safetensors"
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # h comes from the file: no random-init warning
        loaded = load_flownav(path)
    assert not loaded.training
    assert loaded.config == flownav.config
    assert _same_state(loaded.state_dict(), flownav.state_dict())
    for a, b in zip(_outputs(flownav), _outputs(loaded)):
        assert torch.equal(a, b)

    ckpt = load_checkpoint(path)
    assert ckpt.config == flownav.config and ckpt.ema == {} and ckpt.extra == {} and ckpt.meta == {}
    assert any(k.startswith("depth.backbone.") for k in ckpt.model)  # the file needs nothing else
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        header = f.metadata()
    assert header["format"] == W.CHECKPOINT_FORMAT
    assert json.loads(header["config"]) == flownav.config.to_dict()


def test_ema_weights_by_default_raw_on_request(tmp_path, flownav):
    raw = flownav.state_dict()
    ema = {k: v + 1.0 if v.is_floating_point() else v for k, v in raw.items()}
    path = save_checkpoint(tmp_path / "c.safetensors", flownav, ema=ema)
    assert _same_state(load_flownav(path).state_dict(), ema)
    assert _same_state(load_flownav(path, weights="raw").state_dict(), raw)
    with pytest.raises(ValueError, match="weights='best'"):
        load_flownav(path, weights="best")

    # A partial EMA (the U-Net only) overrides just those tensors.
    partial = {k: v for k, v in ema.items() if k.startswith("unet.")}
    path = save_checkpoint(tmp_path / "p.safetensors", flownav, ema=partial)
    got = load_flownav(path).state_dict()
    assert _same_state(got, {**raw, **partial})


def test_ema_sharing_memory_with_the_model_is_saved(tmp_path, flownav):
    """safetensors refuses tensors that share memory; an EMA dict that aliases the model's
    tensors (a common trainer shortcut) must still save and load."""
    ema = dict(flownav.state_dict())  # the very same storages as "model.*"
    path = save_checkpoint(tmp_path / "c.safetensors", flownav, ema=ema)
    assert _same_state(load_checkpoint(path).ema, flownav.state_dict())


def test_extra_tensors_and_meta_round_trip(tmp_path, flownav):
    extra = {
        "optimizer.step": torch.tensor(1234, dtype=torch.int64),
        "optimizer.exp_avg.0": torch.randn(3, 4),
        "rng.torch": torch.randint(0, 255, (16,), dtype=torch.uint8),
    }
    meta = {"epoch": 7, "note": "tiny test", "datasets": ["recon", "go_stanford"], "lr": 1e-4,
            "nested": {"a": [1, 2, 3], "b": None}}
    path = save_checkpoint(tmp_path / "c.safetensors", flownav, extra=extra, meta=meta)
    ckpt = load_checkpoint(path)
    assert ckpt.meta == meta
    assert ckpt.extra.keys() == extra.keys()
    for k, v in extra.items():
        assert ckpt.extra[k].dtype == v.dtype and torch.equal(ckpt.extra[k], v)


def test_save_is_atomic_and_leaves_no_temporary_file(tmp_path, flownav):
    folder = tmp_path / "runs" / "a"  # created on demand
    save_checkpoint(folder / "last.safetensors", flownav)
    assert _files(folder) == {"last.safetensors"}
    save_checkpoint(folder / "last.safetensors", flownav, meta={"epoch": 2})  # overwrite
    assert _files(folder) == {"last.safetensors"}
    assert load_checkpoint(folder / "last.safetensors").meta == {"epoch": 2}


def test_failed_save_keeps_the_old_checkpoint(tmp_path, flownav, model_factory, monkeypatch):
    path = save_checkpoint(tmp_path / "last.safetensors", flownav, meta={"epoch": 1})
    before = path.read_bytes()

    def half_written_then_crash(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\x00" * 100)  # a torn file where the temp file is
        raise RuntimeError("disk full (simulated)")

    monkeypatch.setattr(W, "save_file", half_written_then_crash)  # safetensors' writer, as weights.py calls it
    other = model_factory("tiny", objective="cfm", use_depth=True, seed=1)
    with pytest.raises(RuntimeError, match="disk full"):
        save_checkpoint(path, other, meta={"epoch": 2})
    assert path.read_bytes() == before
    assert _files(tmp_path) == {"last.safetensors"}
    monkeypatch.undo()
    assert load_checkpoint(path).meta == {"epoch": 1}


@pytest.mark.parametrize("saved_depth,listed", [
    (True, "not in the model: depth.backbone."),
    (False, "missing from the checkpoint: depth.backbone."),
], ids=["depth-into-no-depth", "no-depth-into-depth"])
def test_another_variant_fails_listing_the_keys(tmp_path, model_factory, saved_depth, listed):
    source = model_factory("tiny", use_depth=saved_depth)
    path = save_checkpoint(tmp_path / "c.safetensors", source)
    model = model_factory("tiny", use_depth=not saved_depth)
    with pytest.raises(ValueError, match="another variant or size") as info:
        W._load_exact(model, load_checkpoint(path).model, str(path))
    assert listed in str(info.value)
    assert str(path) in str(info.value)


def test_tampered_config_gives_shape_mismatches(tmp_path, flownav):
    """A checkpoint whose header says encoding_size=64 for 32-wide weights."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    path = save_checkpoint(tmp_path / "c.safetensors", flownav)
    with safe_open(str(path), framework="pt") as f:
        header, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    config = json.loads(header["config"])
    config["encoding_size"] = 64
    save_file(tensors, str(tmp_path / "t.safetensors"), metadata={**header, "config": json.dumps(config)})
    with pytest.raises(ValueError, match="shape mismatches") as info:
        load_flownav(tmp_path / "t.safetensors")
    message = str(info.value)  # the first three mismatches by name, then how many in all
    assert ": checkpoint (32, 256) vs model (64, 256)" in message and "in all)" in message


def test_non_checkpoint_files_give_clear_errors(tmp_path):
    (tmp_path / "junk.safetensors").write_bytes(b"this is not a safetensors file at all")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_checkpoint(tmp_path / "junk.safetensors")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_flownav(tmp_path / "junk.safetensors")

    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(ValueError, match="format None"):
        load_checkpoint(tmp_path / "foreign.safetensors")
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_checkpoint(tmp_path / "absent.safetensors")


# -- upstream .pth files: tensors only, never code ----------------------------------------------


class _Payload:
    """Pickles as a call to os.makedirs(marker): proof of code execution if ever unpickled."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


_NOMAD_PREFIXES = [("obs_encoder.net.", "vision_encoder.obs_encoder."),
                   ("goal_encoder.net.", "vision_encoder.goal_encoder."),
                   ("obs_encoder.proj.", "vision_encoder.compress_obs_enc."),
                   ("goal_encoder.proj.", "vision_encoder.compress_goal_enc."),
                   ("transformer.", "vision_encoder.sa_encoder."),
                   ("unet.", "noise_pred_net."), ("dist_head.", "dist_pred_net.")]


def test_upstream_pth_loads_with_weights_only(tmp_path, model_factory):
    """The happy path: a tiny NoMaD in the upstream layout, wrapped as {"state_dict": ...}."""
    model = model_factory("tiny", objective="ddpm", use_depth=False)
    state = {}
    for key, value in model.state_dict().items():
        ours, theirs = next(p for p in _NOMAD_PREFIXES if key.startswith(p[0]))
        state[theirs + key[len(ours):]] = value
    state["vision_encoder.positional_encoding.pos_enc"] = M.sinusoidal_positions(5, 32)
    torch.save({"state_dict": state}, tmp_path / "nomad.pth")
    loaded = W.from_upstream(tmp_path / "nomad.pth", config=model.config)
    assert _same_state(loaded.state_dict(), model.state_dict())


def test_upstream_pth_with_pickled_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "nomad.pth"
    torch.save({"vision_encoder.obs_encoder._conv_stem.weight": torch.zeros(1), "evil": _Payload(marker)}, path)

    with pytest.raises(pickle.UnpicklingError, match="[Ww]eights only load failed"):
        W.from_upstream(path)
    assert not marker.exists()
    depth = FlowNavConfig.preset("tiny", depth_source=str(path))
    with pytest.raises(pickle.UnpicklingError):
        W.build(depth)
    assert not marker.exists()

    # The payload is real: an unsafe load would have run it.
    torch.load(path, weights_only=False)
    assert marker.is_dir()


# --- release files: float16, the depth encoder h left out and found again ------------------


@pytest.fixture
def depth_model(tmp_path):
    """A tiny FlowNav whose h comes from a saved Depth-Anything folder, and that folder."""
    folder = write_tiny_depth_anything(tmp_path / "prior")
    config = FlowNavConfig.preset("tiny", **W.depth_fields_from_source(str(folder)))
    torch.manual_seed(3)
    return W.build(config).eval(), folder


def test_release_file_round_trips_within_float16(depth_model, tmp_path):
    model, folder = depth_model
    path = W.save_release(tmp_path / "release" / "policy.safetensors", model)
    ckpt = load_checkpoint(path)
    assert not any(k.startswith("depth.backbone.") for k in ckpt.model)  # h ships once, beside it
    assert {v.dtype for v in ckpt.model.values() if v.is_floating_point()} == {torch.float16}
    assert ckpt.meta["depth_backbone"]["folder"] == os.path.join("..", "prior")
    loaded = load_flownav(path)
    assert _same_state(loaded.depth.backbone.state_dict(), model.depth.backbone.state_dict())
    for a, b in zip(_outputs(loaded), _outputs(model)):
        assert torch.allclose(a, b, atol=2e-2, rtol=2e-2)
    full = save_checkpoint(tmp_path / "full.safetensors", model)
    assert path.stat().st_size < 0.5 * full.stat().st_size


def test_release_rounded_holds_the_weights_its_release_file_loads(depth_model, tmp_path):
    model, _ = depth_model
    released = load_flownav(W.save_release(tmp_path / "release" / "policy.safetensors", model))
    rounded = W.release_rounded(copy.deepcopy(model))
    assert _same_state(rounded.state_dict(), released.state_dict())
    assert not _same_state(rounded.state_dict(), model.state_dict())  # float32 values moved
    assert _same_state(rounded.depth.backbone.state_dict(), model.depth.backbone.state_dict())


def _reorder_metadata(path: Path) -> None:
    """Rewrite the safetensors header with its metadata keys in reverse order (same length),
    as another process's hash-map order may write them."""
    data = path.read_bytes()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"] = dict(reversed(list(header["__metadata__"].items())))
    text = json.dumps(header, separators=(",", ":")).encode()
    assert len(text) <= n and text != data[8 : 8 + len(text)]
    path.write_bytes(data[:8] + text + b" " * (n - len(text)) + data[8 + n :])


def test_writing_the_same_content_again_leaves_the_file_alone(depth_model, tmp_path):
    model, _ = depth_model
    path = W.save_release(tmp_path / "release" / "policy.safetensors", model, meta={"run": 1})
    _reorder_metadata(path)  # equal content, other bytes
    before = path.read_bytes()
    W.save_release(path, model, meta={"run": 1})
    assert path.read_bytes() == before and list(path.parent.iterdir()) == [path]
    W.save_release(path, model, meta={"run": 2})  # other content: replaced
    assert load_checkpoint(path).meta["run"] == 2


def test_release_file_names_a_missing_or_different_depth_encoder(depth_model, tmp_path):
    model, folder = depth_model
    path = W.save_release(tmp_path / "policy.safetensors", model)
    other = write_tiny_depth_anything(tmp_path / "other", seed=7)
    folder.rename(tmp_path / "elsewhere")
    with pytest.raises(FileNotFoundError, match="prior"):
        load_flownav(path)
    other.rename(folder)  # a different encoder where the file expects its own
    with pytest.raises(ValueError, match="not the one this policy was trained with"):
        load_flownav(path)


def test_release_needs_a_depth_folder_but_not_without_depth(tmp_path, model_factory):
    with pytest.raises(ValueError, match="depth_source 'random' is not a folder"):
        W.save_release(tmp_path / "a.safetensors", model_factory("tiny"))
    plain = model_factory("tiny", use_depth=False)
    loaded = load_flownav(W.save_release(tmp_path / "b.safetensors", plain))
    for a, b in zip(_outputs(loaded), _outputs(plain)):
        assert torch.allclose(a, b, atol=2e-2, rtol=2e-2)
