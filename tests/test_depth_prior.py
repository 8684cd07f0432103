"""The shipped depth prior (data/sample/depth_prior) loads and runs without a word from
transformers: a newcomer's first run (the demo, sim-eval) should print nothing to interpret.

Two notices used to appear, neither about this model. torch.jit.trace (`policy.accelerate`)
reads every attribute of every submodule (torch._jit_internal.module_has_exports: getattr over
dir(module)); on h, a transformers Dinov2Backbone, that reads the deprecated alias
`is_gradient_checkpointing` (a FutureWarning, once per trace) and `loss_function`, which logs
"`loss_type=None` was set in the config but it is unrecognized. Using the default loss:
`ForCausalLMLoss`" because a backbone has no loss. Neither comes from the prior's config.json.
The second is gone at its cause (`model.official_dinov2` sets h's `loss_function` to None); the
first, torch's read of a deprecated property, is silenced around the trace only
(`policy.quiet_attribute_scan`).
"""

from __future__ import annotations

import logging
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from flownav_minimal.depth_prior import load_prior, predict
from flownav_minimal.model import FlowNavConfig
from flownav_minimal.policy import StreamingPolicy, accelerate, quiet_attribute_scan
from flownav_minimal.weights import build, depth_fields_from_source, load_depth_backbone, load_flownav

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
PRIOR = SAMPLE / "depth_prior"
RELEASE = SAMPLE / "checkpoints" / "flownav_small.safetensors"

pytestmark = pytest.mark.skipif(not (PRIOR / "config.json").is_file() or not RELEASE.is_file(),
                                reason="no shipped depth prior or release checkpoint in data/sample")


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextmanager
def transformers_speech():
    """Every warning (warnings module, all categories, each time) and every transformers log
    record at WARNING or above, raised inside the block: yields (warnings, log records).

    transformers' `logger.warning_once` remembers what it said (an lru_cache over all loggers):
    the cache is cleared first, so that a notice given earlier in the session is given again.
    """
    from transformers.utils import logging as hf_logging  # heavy: imported when a test needs it

    hf_logging.warning_once.cache_clear()
    handler = _Records()
    logger = logging.getLogger("transformers")  # the library's root logger; it does not propagate
    logger.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield caught, handler.records
    finally:
        logger.removeHandler(handler)


def _from_transformers(caught) -> list[str]:
    return [f"{w.category.__name__}: {w.message}" for w in caught
            if "transformers" in str(w.filename).replace("\\", "/").split("site-packages")[-1]]


def test_loading_the_shipped_depth_prior_is_quiet():
    """Both loading paths, FlowNav's h (load_depth_backbone) and the whole prior (load_prior),
    and a forward pass of each."""
    frame = np.zeros((1, 96, 96, 3), np.uint8)
    with transformers_speech() as (caught, records):
        config = FlowNavConfig.preset("small", **depth_fields_from_source(str(PRIOR)))
        backbone = load_depth_backbone(config).eval()
        with torch.no_grad():
            backbone(pixel_values=torch.zeros(1, 3, 98, 98))
        predict(load_prior(PRIOR), frame)
    assert _from_transformers(caught) == []
    assert [r.getMessage() for r in records] == []


def test_the_accelerated_tick_with_the_shipped_prior_is_quiet():
    """What sim-eval, the demo's closed loop and its latency stage run: the release checkpoint
    with the shipped prior, traced by policy.accelerate, one streaming tick."""
    with transformers_speech() as (caught, records):
        model = accelerate(load_flownav(RELEASE))
        policy = StreamingPolicy(model)
        frame = torch.zeros(3, *model.config.image_size[::-1])
        while not policy.ready:
            policy.observe(frame)
        with torch.inference_mode():
            policy.sample(policy.context(None), 2, 2)
    assert _from_transformers(caught) == []
    assert [r.getMessage() for r in records] == []


def test_h_as_flownav_builds_it_has_no_loss_to_guess():
    """h of the model the demo builds (the small preset on the shipped prior): torch.jit's
    attribute scan, run bare (no `quiet_attribute_scan`), draws no loss_type line from
    transformers, because h says it has no loss; the scan's one remaining notice, the
    FutureWarning of the deprecated `is_gradient_checkpointing`, is silenced inside
    quiet_attribute_scan, and nothing else is."""
    config = FlowNavConfig.preset("small", **depth_fields_from_source(str(PRIOR)))
    h = build(config).depth.backbone
    assert h.loss_function is None and h.encoder.loss_function is None  # both PreTrainedModels
    with transformers_speech() as (caught, records):
        torch._jit_internal.module_has_exports(h)  # what torch.jit.trace does to every submodule
    assert [r.getMessage() for r in records] == []
    assert all("is_gradient_checkpointing" in m for m in _from_transformers(caught))
    with transformers_speech() as (caught, records), quiet_attribute_scan():
        torch._jit_internal.module_has_exports(h)
    assert _from_transformers(caught) == []
    assert [r.getMessage() for r in records] == []
