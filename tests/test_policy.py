"""Streaming inference must compute exactly what the plain `encode` path computes."""

from __future__ import annotations

import copy

import pytest
import torch

from flownav_minimal.policy import StreamingPolicy

from .conftest import VARIANT_IDS, VARIANTS, make_inputs


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_streaming_equals_encode(tiny_models, variant):
    model = tiny_models[variant]
    config = model.config
    T = config.context_size + 1
    width, height = config.image_size
    g = torch.Generator().manual_seed(3)
    stream = torch.randn(T + 3, 3, height, width, generator=g)  # more frames than the context
    goals = torch.randn(5, 3, height, width, generator=g)

    policy = StreamingPolicy(model)
    policy.prime(stream[:2])
    assert not policy.ready
    for frame in stream[2:]:
        policy.observe(frame)  # each frame encoded once, the oldest dropped
    assert policy.ready

    obs = stream[-T:].reshape(1, 3 * T, height, width)  # the last T frames, oldest first
    with torch.no_grad():
        expected_nav = model.encode(obs.expand(5, -1, -1, -1), goals)
        expected_explore = model.encode(obs, None)
    torch.testing.assert_close(policy.context(goals), expected_nav, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(policy.context(None), expected_explore, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(policy.distances(policy.context(goals)), model.distance(expected_nav),
                               atol=1e-5, rtol=1e-5)

    noise = torch.randn(1, 8, config.len_traj_pred, 2, generator=g)
    # DDPM draws fresh noise at every step: the same generator seed on both sides.
    streamed = policy.sample(policy.context(None), 8, 2, noise=noise, generator=torch.Generator().manual_seed(1))
    plain = model.sample(expected_explore, 8, 2, noise=noise, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(streamed, plain, atol=1e-5, rtol=1e-5)


def test_streaming_encodes_each_frame_once(tiny_models):
    model = tiny_models[("cfm", True)]
    width, height = model.config.image_size
    calls = []
    policy = StreamingPolicy(model)
    original = model.encode_frames
    model.encode_frames = lambda frames: calls.append(frames.shape[0]) or original(frames)
    try:
        for _ in range(10):
            policy.observe(torch.randn(3, height, width))
            if policy.ready:
                policy.context(None)
                policy.context(torch.randn(4, 3, height, width))
    finally:
        del model.encode_frames
    assert calls == [1] * 10  # one frame per tick, never the whole context again


def test_reset_empties_the_context(tiny_models):
    model = tiny_models[("cfm", False)]
    width, height = model.config.image_size
    policy = StreamingPolicy(model)
    policy.prime(torch.randn(4, 3, height, width))
    assert policy.ready
    policy.reset()
    assert not policy.ready
    with pytest.raises(RuntimeError, match="observe more frames"):
        policy.context(None)


def test_goal_candidates_are_one_batched_call(tiny_models):
    model = tiny_models[("ddpm", True)]
    width, height = model.config.image_size
    policy = StreamingPolicy(model)
    policy.prime(torch.randn(4, 3, height, width))
    batches = []
    original = model.encode_goal
    model.encode_goal = lambda cur, goal: batches.append(goal.shape[0]) or original(cur, goal)
    try:
        cond = policy.context(torch.randn(9, 3, height, width))
    finally:
        del model.encode_goal
    assert batches == [9] and cond.shape == (9, model.config.encoding_size)


@pytest.mark.parametrize("variant, spacing", [(("cfm", True), None), (("ddpm", False), None),
                                              (("ddpm", False), "trailing")],
                         ids=["flownav", "nomad", "nomad-trailing"])
def test_accelerated_copy_computes_the_same(tiny_models, variant, spacing):
    """Waypoints of the accelerated copy equal the eager model's within 1e-4 (float32): from
    given noise, from a seeded generator (DDPM draws fresh noise at every step: the same draws
    in the same order), for K = 1, 2, 5, 10, both Euler conventions and both DDPM spacings."""
    from flownav_minimal.model import with_ddpm_spacing
    from flownav_minimal.policy import DenseUnet1D, accelerate

    model = tiny_models[variant] if spacing is None else with_ddpm_spacing(tiny_models[variant], spacing)
    fast = accelerate(model)
    assert any(isinstance(m, DenseUnet1D) for m in fast.modules())  # a small U-Net's weights fit
    assert not any(isinstance(m, DenseUnet1D) for m in model.modules())  # the original is kept
    assert fast.captures_sampler  # Euler (CFM) and diffusers' DDPM step (NoMaD), each one graph
    obs, goal = make_inputs(model.config, batch=3, seed=4)
    mask = torch.tensor([False, True, False])
    with torch.no_grad():
        torch.testing.assert_close(fast.encode(obs, goal, mask), model.encode(obs, goal, mask), atol=1e-4, rtol=1e-4)
        cond = model.encode(obs, goal, mask)
        noise = torch.randn(3, 8, model.config.len_traj_pred, 2, generator=torch.Generator().manual_seed(0))
        for K in (1, 2, 5, 10):
            # trailing K = 1 and 2 start from k = 9 with at most one step after it: A_0's
            # estimate there divides eps_theta's float32 rounding by sqrt(abar_9) = 0.005, and
            # few steps are left to shrink it (1e-4 to 3e-4 measured; leading K = 1: 2e-6)
            tol = 1e-3 if spacing == "trailing" and K <= 2 else 1e-4
            a = fast.sample(cond, 8, K, noise=noise, generator=torch.Generator().manual_seed(1))
            b = model.sample(cond, 8, K, noise=noise, generator=torch.Generator().manual_seed(1))
            torch.testing.assert_close(a, b, atol=tol, rtol=tol)
            a = fast.sample(cond, 4, K, generator=torch.Generator().manual_seed(2))  # noise drawn inside
            b = model.sample(cond, 4, K, generator=torch.Generator().manual_seed(2))
            torch.testing.assert_close(a, b, atol=tol, rtol=tol)
        if variant[0] == "cfm":
            a = fast.sample(cond, 8, 3, noise=noise, euler_convention="upstream", return_normalized=True)
            b = model.sample(cond, 8, 3, noise=noise, euler_convention="upstream", return_normalized=True)
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_accelerated_copy_keeps_matmul_unet_for_large_weights(tiny_models, monkeypatch):
    """A U-Net whose dense matrices would exceed DENSE_UNET_BYTES (the paper-sized one) keeps
    MatmulUnet1D, and its samples are the eager model's."""
    from flownav_minimal import policy

    monkeypatch.setattr(policy, "DENSE_UNET_BYTES", 0)
    model = tiny_models[("cfm", False)]
    fast = policy.accelerate(model)
    assert any(isinstance(m, policy.MatmulUnet1D) for m in fast.modules())
    assert not any(isinstance(m, policy.DenseUnet1D) for m in fast.modules())
    obs, goal = make_inputs(model.config, batch=2, seed=5)
    with torch.no_grad():
        cond = model.encode(obs, goal, torch.tensor([False, True]))
        noise = torch.randn(2, 8, model.config.len_traj_pred, 2, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(fast.sample(cond, 8, 2, noise=noise), model.sample(cond, 8, 2, noise=noise),
                                   atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("conv", [
    torch.nn.Conv1d(2, 16, 3, padding=1), torch.nn.Conv1d(16, 8, 5, padding=2), torch.nn.Conv1d(8, 4, 1),
    torch.nn.Conv1d(8, 8, 3, stride=2, padding=1), torch.nn.ConvTranspose1d(8, 8, 4, 2, 1),
    torch.nn.Conv1d(4, 4, 3, padding=1, bias=False)], ids=["k3", "k5", "k1", "stride2", "transposed", "no-bias"])
def test_sequence_matrix_equals_conv(conv):
    """A convolution over L positions as one matrix on channel-major flattened inputs."""
    from flownav_minimal.policy import sequence_matrix

    for length in (1, 2, 4, 8):
        x = torch.randn(5, conv.in_channels, length)
        weight, bias, l_out = sequence_matrix(conv, length)
        with torch.no_grad():
            expected = conv(x)
        assert l_out == expected.shape[-1]
        torch.testing.assert_close(torch.addmm(bias, x.flatten(1), weight), expected.flatten(1), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("stride, padding, k", [(1, 1, 3), (1, 2, 5), (1, 0, 1), (2, 1, 3)])
def test_matmul_conv_equals_conv(stride, padding, k):
    from flownav_minimal.policy import MatmulConv1d

    for c_in, c_out, length in [(2, 16, 8), (32, 32, 4), (16, 8, 2)]:
        conv = torch.nn.Conv1d(c_in, c_out, k, stride=stride, padding=padding)
        x = torch.randn(5, c_in, length)
        out = MatmulConv1d(conv, length)(x.transpose(1, 2).contiguous()).transpose(1, 2)  # length-major
        torch.testing.assert_close(out, conv(x), atol=1e-5, rtol=1e-5)


def test_matmul_upsample_equals_transposed_conv():
    from flownav_minimal.policy import MatmulUpsample1d

    for c, length in [(8, 1), (16, 2), (32, 4)]:
        conv = torch.nn.ConvTranspose1d(c, c, 4, 2, 1)
        x = torch.randn(3, c, length)
        out = MatmulUpsample1d(conv, length)(x.transpose(1, 2).contiguous()).transpose(1, 2)
        torch.testing.assert_close(out, conv(x), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="kernel 4, stride 2, padding 1"):
        MatmulUpsample1d(torch.nn.ConvTranspose1d(4, 4, 3, 1, 1), 4)


@pytest.mark.parametrize("kind", ["MatmulUnet1D", "DenseUnet1D"])
@pytest.mark.parametrize("down_dims, scale", [((16, 32), False), ((16, 32, 64), True), ((8, 16, 32), False)])
def test_fast_unet_equals_the_unet(kind, down_dims, scale):
    """MatmulUnet1D and DenseUnet1D compute ConditionalUnet1D, eager and traced + frozen:
    per-row times, one shared time, and its FiLM split (film_time + film_context) as the
    samplers use it. To 1e-4, the tolerance on waypoints: with 8 channels in 8 groups each
    GroupNorm normalises one channel over 8 steps, which magnifies float32's reassociation
    (MatmulUnet1D at (8, 16, 32) differs by 1.5e-5)."""
    from flownav_minimal import policy
    from flownav_minimal.model import ConditionalUnet1D

    TOL = 1e-4
    torch.manual_seed(0)
    unet = ConditionalUnet1D(2, 24, down_dims, 32, 3, 8, scale).eval()
    fast = getattr(policy, kind)(unet, 8).eval()
    g = torch.Generator().manual_seed(1)
    a, cond, t = torch.randn(6, 8, 2, generator=g), torch.randn(6, 24, generator=g), torch.rand(6, generator=g)
    with torch.no_grad():
        expected = unet(a, t, cond)
        torch.testing.assert_close(fast(a, t, cond), expected, atol=TOL, rtol=1e-5)
        torch.testing.assert_close(policy._freeze_trace(fast, (a, t, cond))(a, t, cond), expected,
                                   atol=TOL, rtol=1e-5)
        one = torch.tensor([0.25])
        torch.testing.assert_close(fast(a, one, cond), unet(a, one, cond), atol=TOL, rtol=1e-5)
        film = fast.film_context(cond) + fast.film_time(one)  # one row for every sample
        torch.testing.assert_close(fast.body(a, film), unet(a, one, cond), atol=TOL, rtol=1e-5)


@pytest.mark.parametrize("stride", [2, 3])
def test_streaming_with_a_stride_uses_every_stride_th_frame(tiny_models, stride):
    """A model trained on context frames `stride` recorded frames apart (context_spacing) sees
    the same frames when it observes every frame: the newest and every stride-th before it."""
    model = tiny_models[("cfm", True)]
    config = model.config
    T = config.context_size + 1
    width, height = config.image_size
    g = torch.Generator().manual_seed(4)
    stream = torch.randn(stride * (T - 1) + 4, 3, height, width, generator=g)
    policy = StreamingPolicy(model, stride=stride)
    for i, frame in enumerate(stream):
        policy.observe(frame)
        assert policy.ready == (i + 1 >= stride * (T - 1) + 1)
    obs = stream.flip(0)[::stride][:T].flip(0).reshape(1, 3 * T, height, width)  # ..., t - s, t
    goals = torch.randn(3, 3, height, width, generator=g)
    with torch.no_grad():
        expected = model.encode(obs.expand(3, -1, -1, -1), goals)
    torch.testing.assert_close(policy.context(goals), expected, atol=1e-5, rtol=1e-5)


def test_context_stride_converts_the_data_spacing_to_ticks(tiny_models):
    import dataclasses

    from flownav_minimal.policy import context_stride

    config = dataclasses.replace(tiny_models[("cfm", True)].config, context_spacing=4)
    assert context_stride(config, 4.0) == 4  # observing at the data's 4 Hz
    assert context_stride(config, 15.0) == 15  # 4 frames at 4 Hz = 1 s = 15 ticks at 15 Hz
    assert context_stride(config, 1.0) == 1
    with pytest.raises(ValueError, match="rate_hz"):
        context_stride(config, 0.0)
    with pytest.raises(ValueError, match="stride"):
        StreamingPolicy(tiny_models[("cfm", True)], stride=0)


def test_bench_tick_fills_a_spaced_context(tiny_models):
    """The benchmark's streaming tick primes as many frames as the policy keeps, so that a model
    trained with context_spacing > 1 (the sample data's 4) can be timed."""
    import dataclasses

    from flownav_minimal.bench import make_tick

    model = tiny_models[("cfm", False)]
    spaced = copy.deepcopy(model)
    spaced.config = dataclasses.replace(model.config, context_spacing=4)
    for task in ("explore", "navigate"):
        tick = make_tick(spaced, "streaming", task, K=1)
        tick = tick[0] if isinstance(tick, tuple) else tick
        assert tick().shape[-2:] == (model.config.len_traj_pred, 2)


@pytest.mark.parametrize("variant", [("cfm", True), ("ddpm", False)], ids=["flownav", "nomad"])
def test_guided_sampling_is_the_same_accelerated_and_streamed(tiny_models, variant):
    """Guidance on the accelerated copy (CFM: GuidedEulerGraph; DDPM: the eager loop) equals the
    eager model's within 1e-4; StreamingPolicy.sample(guidance=w) guides from its own
    goal-masked context."""
    from flownav_minimal.policy import accelerate

    model = tiny_models[variant]
    fast = accelerate(model)
    config = model.config
    width, height = config.image_size
    frames = torch.randn(config.context_size + 1, 3, height, width, generator=torch.Generator().manual_seed(2))
    goals = torch.randn(2, 3, height, width, generator=torch.Generator().manual_seed(3))
    noise = torch.randn(2, 8, config.len_traj_pred, 2, generator=torch.Generator().manual_seed(4))
    policy = StreamingPolicy(model)
    policy.prime(frames)
    cond, masked = policy.context(goals), policy.context(None).expand(2, -1)
    for K in (1, 2, 5):
        expected = model.sample(cond, 8, K, noise=noise, generator=torch.Generator().manual_seed(5),
                                guidance=3.0, cond_masked=masked)
        torch.testing.assert_close(fast.sample(cond, 8, K, noise=noise, generator=torch.Generator().manual_seed(5),
                                               guidance=3.0, cond_masked=masked), expected, atol=1e-4, rtol=1e-4)
        streamed = policy.sample(cond, 8, K, noise=noise, generator=torch.Generator().manual_seed(5), guidance=3.0)
        torch.testing.assert_close(streamed, expected, atol=1e-5, rtol=1e-5)
    plain = fast.sample(cond, 8, 2, noise=noise, generator=torch.Generator().manual_seed(5))
    guided = fast.sample(cond, 8, 2, noise=noise, generator=torch.Generator().manual_seed(5), guidance=3.0,
                         cond_masked=masked)
    assert (plain - guided).abs().max() > 1e-3  # a separate graph per weight, not the cached plain one
