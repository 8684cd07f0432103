"""Tests of flownav_minimal.model, and of the weights.py formats it loads from, whose answers are
known in advance.

Sections follow model.py: samplers (Euler, DDPM) and the CFM path; goal masking; shape
contracts and preprocessing; the paper configuration against the upstream manifests; loading
upstream weights; the three depth sources; golden tensors; the config.

Golden tensors live in tests/golden/tiny_goldens.safetensors; `make_goldens` (below) writes
them, see its docstring for when and how to regenerate.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import warnings
from pathlib import Path

import pytest
import torch

from flownav_minimal import model as M
from flownav_minimal import weights as W
from flownav_minimal.model import FlowNav, FlowNavConfig, euler, normalize_images

from .conftest import load_depth_backbone_state, make_inputs, write_tiny_depth_anything

VARIANTS = [("cfm", True), ("cfm", False), ("ddpm", True), ("ddpm", False)]
VARIANT_IDS = ["flownav", "flownav-no-depth", "nomad-depth", "nomad"]
GOLDEN_PATH = Path(__file__).resolve().parent / "golden" / "tiny_goldens.safetensors"
RANDOM_DEPTH_WARNING = r"(?s).*RANDOM INIT"


def _close(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-6) -> bool:
    return a.shape == b.shape and torch.allclose(a, b, atol=atol, rtol=0)


# =============================================================================================
# 1. Euler: exact on fields whose Euler answer is known
# =============================================================================================

KS = list(range(1, 11))
CONVENTION_KS = [("k_evals", k) for k in KS] + [("upstream", k) for k in KS if k >= 2]


@pytest.mark.parametrize("convention,K", CONVENTION_KS)
def test_euler_constant_field_is_exact(convention, K):
    """dx/dt = c integrates to x0 + c for any step count."""
    g = torch.Generator().manual_seed(K)
    x0 = torch.randn(5, 8, 2, generator=g, dtype=torch.float64)
    c = torch.randn(1, 8, 2, generator=g, dtype=torch.float64)
    x1 = euler(lambda x, t: c.expand_as(x), x0, K, convention)
    assert _close(x1, x0 + c, atol=1e-12)


@pytest.mark.parametrize("convention,K", CONVENTION_KS)
def test_euler_cfm_optimal_field_reaches_x1(convention, K):
    """The CFM field toward a fixed x1, v(x, t) = (x1 - x) / (1 - t), is linear in x.

    Euler is exact on it: if x_t = x0 + t (x1 - x0) lies on the straight path, then
    x1 - x_t = (1 - t)(x1 - x0), so v = x1 - x0 and one step of any size h lands on
    x0 + (t + h)(x1 - x0), still on the path. The last step starts at t = 1 - h < 1, so the
    field is never evaluated at t = 1. Hence x(1) = x1 for every K.
    """
    g = torch.Generator().manual_seed(100 + K)
    x0 = torch.randn(4, 8, 2, generator=g, dtype=torch.float64)
    target = torch.randn(4, 8, 2, generator=g, dtype=torch.float64)

    def v(x, t):
        assert bool((t < 1).all()), "the field must never be evaluated at t = 1"
        return (target - x) / (1 - t.to(x.dtype))[:, None, None]

    assert _close(euler(v, x0, K, convention), target, atol=1e-10)


@pytest.mark.parametrize("convention,K", CONVENTION_KS)
def test_euler_linear_in_t_is_the_left_riemann_sum(convention, K):
    """v = a t is NOT integrated exactly (that would be a / 2): Euler evaluates at the left
    end of each step, so with n steps of h = 1/n the answer is a * h^2 * (0 + 1 + .. + n-1)
    = a (n - 1) / (2 n). n = K ("k_evals") or K - 1 ("upstream")."""
    n = K if convention == "k_evals" else K - 1
    x0 = torch.zeros(2, 8, 2, dtype=torch.float64)
    a = 3.0
    x1 = euler(lambda x, t: a * t.to(x.dtype)[:, None, None] * torch.ones_like(x), x0, K, convention)
    assert _close(x1, torch.full_like(x0, a * (n - 1) / (2 * n)), atol=1e-12)


@pytest.mark.parametrize("K", KS)
def test_euler_k_evals_calls_velocity_K_times_at_k_over_K(K):
    times = []

    def v(x, t):
        times.append(float(t[0]))
        return torch.zeros_like(x)

    euler(v, torch.zeros(3, 8, 2), K, "k_evals")
    assert len(times) == K
    assert times == pytest.approx([k / K for k in range(K)], abs=1e-6)


@pytest.mark.parametrize("K", [k for k in KS if k >= 2])
def test_euler_upstream_calls_velocity_K_minus_1_times_on_linspace(K):
    times = []

    def v(x, t):
        times.append(float(t[0]))
        return torch.zeros_like(x)

    euler(v, torch.zeros(3, 8, 2), K, "upstream")
    assert len(times) == K - 1
    assert times == pytest.approx(torch.linspace(0, 1, K)[:-1].tolist(), abs=1e-6)


def test_euler_rejects_bad_step_counts_and_conventions():
    x0 = torch.zeros(1, 8, 2)
    with pytest.raises(ValueError, match="K=0"):
        euler(lambda x, t: x, x0, 0, "k_evals")
    with pytest.raises(ValueError, match="K=1"):
        euler(lambda x, t: x, x0, 1, "upstream")
    with pytest.raises(ValueError, match="rk4"):
        euler(lambda x, t: x, x0, 4, "rk4")


@pytest.mark.parametrize("convention,K,expected_calls", [
    (None, 1, 1), (None, 2, 2), (None, 10, 10), ("upstream", 2, 1), ("upstream", 10, 9),
])
def test_cfm_sample_counts_velocity_evaluations(tiny_models, monkeypatch, convention, K, expected_calls):
    """FlowNav.sample with K steps: K evaluations ("k_evals", the default) or K - 1 ("upstream")."""
    model = tiny_models[("cfm", False)]
    calls = []
    monkeypatch.setattr(model, "velocity", lambda x, t, c: calls.append(t) or torch.zeros_like(x))
    noise = torch.randn(2, 3, 8, 2)
    out = model.sample(torch.zeros(2, 32), num_samples=3, steps=K, noise=noise,
                       euler_convention=convention, return_normalized=True)
    assert len(calls) == expected_calls
    assert _close(out, noise)  # a zero field leaves A_0 where it is


def test_the_sampler_runs_any_velocity_field():
    """`Sampler` is FlowNav's sampling loop with no FlowNav in it: on the constant field
    v = u, K Euler steps take A_0 exactly to A_1 = A_0 + u, for any K; the S samples of one
    context are adjacent and see its cond; the waypoints are A_1 unnormalised and summed."""
    config = FlowNavConfig.preset("tiny", objective="cfm", use_depth=False)
    sampler = M.Sampler(config)
    B, S, T_a = 2, 3, config.len_traj_pred
    noise = torch.randn(B, S, T_a, 2, generator=torch.Generator().manual_seed(0))
    u = torch.tensor([0.25, -0.5])
    cond = torch.tensor([[1.0], [2.0]]).expand(B, 32)
    seen = []

    def velocity(a_t, t, c):
        seen.append(c)
        return u.expand_as(a_t)

    for K in (1, 4):
        out = sampler(velocity, cond, S, K, noise=noise, return_normalized=True)
        assert _close(out, noise + u, atol=1e-6)
    assert all(torch.equal(c, cond.repeat_interleave(S, dim=0)) for c in seen) and len(seen) == 5
    expected = M.deltas_to_waypoints(M.unnormalize_deltas(noise + u, config.action_min, config.action_max))
    assert _close(sampler(velocity, cond, S, 2, noise=noise), expected, atol=1e-6)
    with pytest.raises(ValueError, match="noise has shape"):
        sampler(velocity, cond, S + 1, 2, noise=noise)
    with pytest.raises(ValueError, match="noise_scheduler"):
        M.Sampler(FlowNavConfig.preset("tiny", objective="ddpm", use_depth=False))


# =============================================================================================
# 2. The CFM path, eqs. (9) and (8) (FlowNav's (11) and (10)): x_t = t x1 + (1 - t) x0, u_t = x1 - x0
# =============================================================================================


def test_cfm_path_matches_the_paper(tiny_models):
    model = tiny_models[("cfm", True)]
    fm = model.flow_matcher
    assert float(fm.sigma) == 0.0
    g = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn(6, 8, 2, generator=g), torch.randn(6, 8, 2, generator=g)

    t, xt, ut = fm.sample_location_and_conditional_flow(x0, x1)
    assert t.shape == (6,) and bool(((t >= 0) & (t <= 1)).all())
    tt = t[:, None, None]
    assert _close(xt, tt * x1 + (1 - tt) * x0)
    assert _close(ut, x1 - x0)

    _, xt0, _ = fm.sample_location_and_conditional_flow(x0, x1, t=torch.zeros(6))
    _, xt1, _ = fm.sample_location_and_conditional_flow(x0, x1, t=torch.ones(6))
    assert _close(xt0, x0)  # x_t(0) = x_0
    assert _close(xt1, x1)  # x_t(1) = x_1


@pytest.mark.parametrize("shape", [(6, 8, 2), (1, 8, 2), (4, 3)])
def test_cfm_path_equals_torchcfm_for_the_same_t_and_noise(tiny_models, shape):
    """model.cfm_path, eqs. (10)-(11) written out, gives what FlowNav.loss trains on: torchcfm's
    ConditionalFlowMatcher(sigma=0).sample_location_and_conditional_flow for the same noise A_0,
    trajectory A_1 and t, to 1e-6, also for the t that torchcfm draws itself (as the loss lets it);
    and the written-out path starts at A_0 (t = 0) and ends at A_1 (t = 1)."""
    fm = tiny_models[("cfm", True)].flow_matcher  # the one FlowNav.loss calls
    assert float(fm.sigma) == 0.0
    g = torch.Generator().manual_seed(len(shape) + shape[0])
    noise, trajectory = torch.randn(*shape, generator=g), torch.randn(*shape, generator=g)
    B = shape[0]

    t = torch.rand(B, generator=g)
    _, a_t_ref, u_t_ref = fm.sample_location_and_conditional_flow(noise, trajectory, t=t)
    a_t, u_t = M.cfm_path(noise, trajectory, t)
    assert _close(a_t, a_t_ref) and _close(u_t, u_t_ref)

    t_drawn, a_t_ref, u_t_ref = fm.sample_location_and_conditional_flow(noise, trajectory)
    a_t, u_t = M.cfm_path(noise, trajectory, t_drawn)
    assert _close(a_t, a_t_ref) and _close(u_t, u_t_ref)

    a_0, _ = M.cfm_path(noise, trajectory, torch.zeros(B))
    a_1, _ = M.cfm_path(noise, trajectory, torch.ones(B))
    assert _close(a_0, noise) and _close(a_1, trajectory)


def _loss_batch(config: FlowNavConfig, B: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    width, height = config.image_size
    T = config.context_size + 1
    return {
        "obs": torch.randint(0, 256, (B, 3 * T, height, width), generator=g, dtype=torch.uint8),
        "goal": torch.randint(0, 256, (B, 3, height, width), generator=g, dtype=torch.uint8),
        "actions": torch.cumsum(torch.rand(B, config.len_traj_pred, 2, generator=g), dim=1),
        "distance": torch.randint(0, 20, (B,), generator=g).float(),
        "action_mask": torch.tensor([1.0, 0.0, 1.0][:B] + [1.0] * max(0, B - 3)),
        "goal_mask": torch.tensor([False, True, False][:B] + [False] * max(0, B - 3)),
        "goal_pose": torch.randn(B, 4, generator=g),  # (x, y, cos, sin); read only where f_p exists
    }


def test_losses_as_dict_keeps_the_graph(model_factory):
    model = model_factory("tiny", use_depth=False).train()
    parts = model.loss(_loss_batch(model.config)).as_dict()
    assert set(parts) == {"loss", "action_loss", "dist_loss", "pose_loss"}
    assert float(parts["pose_loss"]) == 0.0 and model.pose_head is None  # goal_pose_weight 0: no f_p
    parts["loss"].backward()  # the tensors are the graph's own, not copies
    assert any(p.grad is not None for p in model.parameters())


def test_cfm_loss_regresses_v_theta_on_u_t(tiny_models, monkeypatch):
    """The loss feeds v_theta (x_t, t) from the torchcfm path and compares it with u_t.

    With v_theta := 0 the action loss is the masked mean of |u_t|^2; the distance loss counts
    only rows whose goal is visible; L = alpha L_dist + (1 - alpha) L_action.
    """
    model = tiny_models[("cfm", False)]
    seen = {}
    original = model.flow_matcher.sample_location_and_conditional_flow

    def spy_path(x0, x1, *a, **kw):
        out = original(x0, x1, *a, **kw)
        seen.update(x0=x0, x1=x1, t=out[0], xt=out[1], ut=out[2])
        return out

    def spy_velocity(a_t, t, cond):
        seen.update(v_in=a_t, v_t=t)
        return torch.zeros_like(a_t)

    monkeypatch.setattr(model.flow_matcher, "sample_location_and_conditional_flow", spy_path)
    monkeypatch.setattr(model, "velocity", spy_velocity)
    batch = _loss_batch(model.config)
    with torch.no_grad():
        losses = model.loss(batch)
        cond = model.encode(M.normalize_images(batch["obs"]), M.normalize_images(batch["goal"]),
                            batch["goal_mask"])
        dist = model.distance(cond)

    assert _close(seen["x1"], model.normalized_actions(batch["actions"]))
    tt = seen["t"][:, None, None]
    assert _close(seen["xt"], tt * seen["x1"] + (1 - tt) * seen["x0"])
    assert _close(seen["ut"], seen["x1"] - seen["x0"])
    assert seen["v_in"] is seen["xt"] and seen["v_t"] is seen["t"]

    per_sample = (seen["ut"] ** 2).mean(dim=(1, 2))
    expected_action = (per_sample[0] + per_sample[2]) / 2  # action_mask = [1, 0, 1]
    expected_dist = ((dist[0] - batch["distance"][0]) ** 2 + (dist[2] - batch["distance"][2]) ** 2) / 2
    assert float(losses.action_loss) == pytest.approx(float(expected_action), rel=1e-5)
    assert float(losses.dist_loss) == pytest.approx(float(expected_dist), rel=1e-5)
    a = model.config.alpha
    assert float(losses.loss) == pytest.approx(a * float(expected_dist) + (1 - a) * float(expected_action), rel=1e-5)


def test_goal_pose_loss_is_counted_on_visible_positive_goals(model_factory):
    """f_p (goal_pose_weight = beta > 0): L = alpha L_dist + (1 - alpha) L_action + beta L_pose,
    L_pose the squared error of f_p(c) against (x / distance_scale, y / distance_scale, cos, sin)
    over the rows whose goal is visible and not a negative; the warm-up loss adds beta L_pose on
    g's token."""
    model = model_factory("tiny", use_depth=False, goal_pose_weight=0.5, distance_scale=4.0).eval()  # no dropout
    batch = _loss_batch(model.config, B=4)  # goal_mask [F, T, F, F]
    batch["negative"] = torch.tensor([False, False, False, True])
    batch["goal_pose"] = torch.tensor([[4.0, -2.0, 1.0, 0.0], [1.0, 1.0, 0.0, 1.0],
                                       [8.0, 4.0, 0.0, -1.0], [9.0, 9.0, 1.0, 0.0]])
    with torch.no_grad():
        torch.manual_seed(0)
        losses = model.loss(batch)
        cond = model.encode(M.normalize_images(batch["obs"]), M.normalize_images(batch["goal"]),
                            batch["goal_mask"])
        pred = model.pose_head(cond)
        token = model.encode_goal(M.normalize_images(batch["obs"])[:, -3:], M.normalize_images(batch["goal"]))
        warm = model.goal_distance_loss(batch)
        pred_warm = model.pose_head(token)
    target = torch.cat([batch["goal_pose"][:, :2] / 4.0, batch["goal_pose"][:, 2:]], dim=1)
    expected = ((pred - target) ** 2).mean(dim=1)[[0, 2]].mean()  # row 1 masked, row 3 a negative
    assert float(losses.pose_loss) == pytest.approx(float(expected), rel=1e-5)
    a = model.config.alpha
    total = a * float(losses.dist_loss) + (1 - a) * float(losses.action_loss) + 0.5 * float(expected)
    assert float(losses.loss) == pytest.approx(total, rel=1e-5)
    expected_warm = ((pred_warm - target) ** 2).mean(dim=1)[:3].mean()  # every goal visible; row 3 a negative
    assert float(warm.pose_loss) == pytest.approx(float(expected_warm), rel=1e-5)
    assert float(warm.loss) == pytest.approx(float(warm.dist_loss) + 0.5 * float(expected_warm), rel=1e-5)
    del batch["goal_pose"]
    with pytest.raises(ValueError, match="goal_pose"):
        model.loss(batch)


# =============================================================================================
# 3. DDPM, eqs. (1)-(2): the scheduler, the forward process and an oracle-driven sampler
# =============================================================================================


def test_ddpm_scheduler_is_nomads_squared_cosine():
    """NoMaD's DDPMScheduler(10, squaredcos_cap_v2, clip_sample, epsilon); abar_k has the
    closed form f(k+1)/f(0) with f(s) = cos^2(((s/N) + 0.008)/1.008 * pi/2) (up to the 0.999
    beta cap, inactive here)."""
    model = FlowNav(FlowNavConfig.preset("tiny", objective="ddpm", use_depth=False))
    cfg = model.noise_scheduler.config
    assert (cfg.num_train_timesteps, cfg.beta_schedule, cfg.clip_sample, cfg.prediction_type) == (
        10, "squaredcos_cap_v2", True, "epsilon")

    def f(s):
        return math.cos((s / 10 + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - f(k + 1) / f(k), 0.999) for k in range(10)]
    abar = torch.cumprod(1 - torch.tensor(betas, dtype=torch.float64), 0)
    assert torch.allclose(model.noise_scheduler.alphas_cumprod.double(), abar, atol=1e-6)


def test_ddpm_loss_predicts_the_noise_of_eq_2(tiny_models, monkeypatch):
    """A_k = sqrt(abar_k) A_0 + sqrt(1 - abar_k) eps, A_0 the clean action (DDPM's notation; CFM's
    A_1), and eps is the regression target."""
    model = tiny_models[("ddpm", False)]
    seen = {}
    original = model.noise_scheduler.add_noise

    def spy_add_noise(x1, eps, k):
        out = original(x1, eps, k)
        seen.update(x1=x1, eps=eps, k=k, a_k=out)
        return out

    def spy_velocity(a_k, k, cond):
        seen.update(v_in=a_k, v_k=k)
        return torch.zeros_like(a_k)

    monkeypatch.setattr(model.noise_scheduler, "add_noise", spy_add_noise)
    monkeypatch.setattr(model, "velocity", spy_velocity)
    batch = _loss_batch(model.config)
    with torch.no_grad():
        losses = model.loss(batch)
    abar = model.noise_scheduler.alphas_cumprod[seen["k"]][:, None, None]
    assert bool(((seen["k"] >= 0) & (seen["k"] < 10)).all())
    assert _close(seen["x1"], model.normalized_actions(batch["actions"]))
    assert _close(seen["a_k"], abar.sqrt() * seen["x1"] + (1 - abar).sqrt() * seen["eps"], atol=1e-5)
    assert seen["v_in"] is seen["a_k"] and seen["v_k"] is seen["k"]
    per_sample = (seen["eps"] ** 2).mean(dim=(1, 2))
    assert float(losses.action_loss) == pytest.approx(float((per_sample[0] + per_sample[2]) / 2), rel=1e-5)


# diffusers' "leading" spacing: step ratio 10 // K, timesteps k * ratio, largest first;
# "trailing": round(10, 10 - 10 / K, ...) - 1, from the last trained step down.
DDPM_TIMESTEPS = {"leading": {10: [9, 8, 7, 6, 5, 4, 3, 2, 1, 0], 5: [8, 6, 4, 2, 0], 2: [5, 0], 1: [0]},
                  "trailing": {10: [9, 8, 7, 6, 5, 4, 3, 2, 1, 0], 5: [9, 7, 5, 3, 1], 2: [9, 4], 1: [9]}}


@pytest.mark.parametrize("spacing", ["leading", "trailing"])
@pytest.mark.parametrize("K", [10, 5, 2, 1])
def test_ddpm_sampler_recovers_x0_with_a_perfect_noise_predictor(tiny_models, monkeypatch, K, spacing):
    """An oracle that knows x0 predicts eps = (A_k - sqrt(abar_k) x0) / sqrt(1 - abar_k).

    Then every step's x0-estimate is x0 itself; the last step (abar_prev = 1, so no variance)
    returns it, so the sampler must end exactly at x0 whatever noise it injected on the way,
    under either timestep spacing. x0 is inside [-1, 1] because clip_sample clips the
    x0-estimate there.
    """
    model = M.with_ddpm_spacing(tiny_models[("ddpm", False)], spacing)
    B, S, T_a = 2, 3, model.config.len_traj_pred
    g = torch.Generator().manual_seed(K)
    x0 = torch.rand(B * S, T_a, 2, generator=g) * 1.8 - 0.9
    noise = torch.randn(B, S, T_a, 2, generator=g)
    abar_all = model.noise_scheduler.alphas_cumprod
    steps_seen = []

    def oracle(x, k, cond):
        assert k.shape == (x.shape[0],)
        steps_seen.append(int(k[0]))
        abar = abar_all[k].to(x.dtype)[:, None, None]
        return (x - abar.sqrt() * x0) / (1 - abar).sqrt()

    monkeypatch.setattr(model, "velocity", oracle)
    out = model.sample(torch.zeros(B, model.config.encoding_size), num_samples=S, steps=K,
                       noise=noise, generator=torch.Generator().manual_seed(1), return_normalized=True)
    assert steps_seen == DDPM_TIMESTEPS[spacing][K]  # exactly K noise predictions
    # one step from k = 9 alone divides the float32 rounding by sqrt(abar_9) = 0.005
    atol = 1e-4 if steps_seen == [9] else 1e-5
    assert _close(out.reshape(B * S, T_a, 2), x0, atol=atol)

    steps_seen.clear()
    c = torch.zeros(B * S, 32)
    direct = M.ddpm_denoise(lambda x, k: model.velocity(x, k, c), noise.reshape(B * S, T_a, 2),
                            model.sampler.inference_scheduler(K), generator=torch.Generator().manual_seed(2))
    assert len(steps_seen) == K and _close(direct, x0, atol=atol)


def test_the_ddpm_spacing_is_a_sampling_setting_of_the_same_network(tiny_models):
    """with_ddpm_spacing shares the weights and changes only which steps run: at K = 10 both
    spacings run 9..0 and give the same samples; the config refuses other spacings, and a CFM
    model has none to change."""
    model = tiny_models[("ddpm", False)]
    assert model.config.ddpm_timestep_spacing == "leading"  # diffusers' default, upstream NoMaD's
    trailing = M.with_ddpm_spacing(model, "trailing")
    assert trailing.config.ddpm_timestep_spacing == "trailing" and model.config.ddpm_timestep_spacing == "leading"
    assert trailing.unet is model.unet
    cond = torch.randn(2, model.config.encoding_size, generator=torch.Generator().manual_seed(0))
    a, b = (m.sample(cond, 4, 10, generator=torch.Generator().manual_seed(1)) for m in (model, trailing))
    assert torch.equal(a, b)
    a, b = (m.sample(cond, 4, 1, generator=torch.Generator().manual_seed(1)) for m in (model, trailing))
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="ddpm_timestep_spacing"):
        FlowNavConfig.preset("tiny", ddpm_timestep_spacing="linspace")
    with pytest.raises(ValueError, match="DDPM setting"):
        M.with_ddpm_spacing(tiny_models[("cfm", False)], "trailing")


@pytest.mark.parametrize("K", [0, 11])
def test_ddpm_steps_out_of_range_raise(tiny_models, K):
    model = tiny_models[("ddpm", False)]
    with pytest.raises(ValueError, match=f"K={K}"):
        model.sample(torch.zeros(1, 32), num_samples=1, steps=K)


# =============================================================================================
# 4. A masked goal has no influence
# =============================================================================================


def _outputs(model, obs, goal, goal_mask, seed=0):
    with torch.no_grad():
        cond = model.encode(obs, goal, goal_mask)
        noise = torch.randn(obs.shape[0], 4, model.config.len_traj_pred, 2,
                            generator=torch.Generator().manual_seed(seed))
        samples = model.sample(cond, num_samples=4, steps=3, noise=noise,
                               generator=torch.Generator().manual_seed(seed + 1))
        return cond, model.distance(cond), samples


def _tiny_inputs(model, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    w, h = model.config.image_size
    obs = torch.randn(B, 3 * (model.config.context_size + 1), h, w, generator=g)
    goal_a = torch.randn(B, 3, h, w, generator=g)
    goal_b = torch.randn(B, 3, h, w, generator=g) * 3 + 1
    return obs, goal_a, goal_b


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_masked_goal_has_no_influence(tiny_models, variant):
    model = tiny_models[variant]
    obs, goal_a, goal_b = _tiny_inputs(model)
    masked = torch.ones(2, dtype=torch.bool)
    ref = _outputs(model, obs, goal_a, masked)
    for goal in (goal_b, None, torch.full_like(goal_a, float("nan"))):
        out = _outputs(model, obs, goal, masked if goal is not None else None)
        for r, o in zip(ref, out):
            assert bool(torch.isfinite(o).all())
            assert _close(r, o, atol=1e-6)


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_unmasked_goal_changes_cond(tiny_models, variant):
    """The sanity check opposite to the one above: a visible goal matters."""
    model = tiny_models[variant]
    obs, goal_a, goal_b = _tiny_inputs(model)
    visible = torch.zeros(2, dtype=torch.bool)
    with torch.no_grad():
        ca = model.encode(obs, goal_a, visible)
        cb = model.encode(obs, goal_b, visible)
        cm = model.encode(obs, None)
    assert float((ca - cb).abs().max()) > 1e-3
    assert float((ca - cm).abs().max()) > 1e-3


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_exploration_never_runs_the_goal_encoder(tiny_models, monkeypatch, variant):
    model = tiny_models[variant]
    obs, goal_a, _ = _tiny_inputs(model)
    with torch.no_grad():
        ref = model.encode(obs, None)

    def boom(*args, **kwargs):
        raise AssertionError("the goal encoder ran for a masked goal")

    monkeypatch.setattr(model.goal_encoder, "forward", boom)
    with torch.no_grad():
        a = model.encode(obs, goal_a, torch.ones(2, dtype=torch.bool))
        b = model.encode(obs, None)
    assert _close(a, ref) and _close(b, ref)


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_mixed_batch_rows_are_independent(tiny_models, variant):
    """In a batch with one masked row (its goal full of NaN) and one visible row, each row's
    context equals the one computed alone."""
    model = tiny_models[variant]
    obs, goal_a, _ = _tiny_inputs(model)
    goal = goal_a.clone()
    goal[0] = float("nan")
    with torch.no_grad():
        mixed = model.encode(obs, goal, torch.tensor([True, False]))
        alone0 = model.encode(obs[:1], None)
        alone1 = model.encode(obs[1:], goal_a[1:], torch.tensor([False]))
    assert _close(mixed[0], alone0[0], atol=1e-5)
    assert _close(mixed[1], alone1[0], atol=1e-5)


def test_goal_none_with_a_visible_goal_raises(tiny_models):
    model = tiny_models[("cfm", False)]
    obs, _, _ = _tiny_inputs(model)
    with pytest.raises(ValueError, match="goal is None"):
        model.encode(obs, None, torch.tensor([True, False]))


def _encoder_as_before(config: FlowNavConfig) -> torch.nn.TransformerEncoder:
    """F's layers as FlowNav built them before F was `StateTransformer`: an
    nn.TransformerEncoder of pre-norm GELU layers (norm_first, batch_first), from the same
    config values."""
    D = config.encoding_size
    layer = torch.nn.TransformerEncoderLayer(
        d_model=D, nhead=config.mha_num_attention_heads, dim_feedforward=config.mha_ff_dim_factor * D,
        dropout=config.transformer_dropout, activation="gelu", batch_first=True, norm_first=True,
    )
    return torch.nn.TransformerEncoder(layer, config.mha_num_attention_layers, enable_nested_tensor=False).eval()


def _fuse_as_before(encoder, config, obs_tokens, depth_token, goal_token, goal_mask):
    """FlowNav.fuse as it was before F was `StateTransformer`, line for line: goal masking,
    positions, key padding, the encoder, the masked mean. -> (B, D)"""
    B, _, D = obs_tokens.shape
    if goal_token is None:
        goal_token = obs_tokens.new_zeros(B, D)
    else:
        goal_token = torch.where(goal_mask[:, None], torch.zeros_like(goal_token), goal_token)
    parts = [obs_tokens] + ([depth_token[:, None]] if depth_token is not None else []) + [goal_token[:, None]]
    tokens = torch.cat(parts, dim=1) + M.sinusoidal_positions(config.num_tokens, D)  # (B, N, D)
    N = tokens.shape[1]
    padding = torch.zeros(B, N, dtype=torch.bool)
    padding[:, -1] = goal_mask
    out = encoder(tokens, src_key_padding_mask=padding)  # (B, N, D)
    T = config.context_size
    factor = (T + 2) / (T + 1) if config.legacy_mask_scale else N / (N - 1)
    scale = torch.where(goal_mask, factor, 1.0).to(out.dtype)[:, None]
    weights = torch.ones(B, N, dtype=out.dtype) * scale
    weights[:, -1] = (~goal_mask).to(out.dtype)
    return (out * weights[..., None]).mean(dim=1)


@pytest.mark.parametrize("fused_kernel", [True, False], ids=["fused-kernel", "plain-ops"])
@pytest.mark.parametrize("use_depth,legacy", [(False, False), (True, False), (True, True)])
def test_state_transformer_is_the_transformer_encoder_it_replaced(model_factory, use_depth, legacy,
                                                                  fused_kernel):
    """F takes the state dict of the nn.TransformerEncoder it replaced as it is (a checkpoint's
    `transformer.layers.{i}.*`, no positional encoding; FlowNav's keys are the same, in the same
    order), and then computes what FlowNav.fuse computed on it: visible goals, masked goals, an
    absent goal token, within 1e-6, with torch's fused inference kernel and with the plain ops
    that export traces."""
    model = model_factory("tiny", use_depth=use_depth, legacy_mask_scale=legacy)
    cfg = model.config
    torch.manual_seed(1)  # other weights than the model's
    encoder = _encoder_as_before(cfg)
    ours = [k for k in model.state_dict() if k.startswith("transformer.")]
    assert ours == [f"transformer.{k}" for k in encoder.state_dict()]
    model.transformer.load_state_dict(encoder.state_dict(), strict=True)
    B, D = 3, cfg.encoding_size
    g = torch.Generator().manual_seed(0)
    obs_tokens = torch.randn(B, cfg.context_size + 1, D, generator=g)
    depth = torch.randn(B, D, generator=g) if use_depth else None
    goal = torch.randn(B, D, generator=g)
    cases = [(goal, torch.tensor([True, False, True])), (goal, torch.zeros(B, dtype=torch.bool)),
             (None, torch.ones(B, dtype=torch.bool))]
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(fused_kernel)
    try:
        with torch.no_grad():
            for goal_token, mask in cases:
                cond = model.transformer(obs_tokens, depth, goal_token, mask)  # (B, D)
                before = _fuse_as_before(encoder, cfg, obs_tokens, depth, goal_token, mask)
                assert _close(cond, before, atol=1e-6)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)


@pytest.mark.parametrize("use_depth,legacy", [
    (False, False), (False, True), (True, False),
    (True, True),
])
def test_fuse_averages_as_specified(model_factory, use_depth, legacy):
    """Masked goal: mean over the N - 1 kept token outputs, i.e. sum(kept) / N * N / (N - 1);
    with legacy_mask_scale the factor is NoMaD's (T_o + 2) / (T_o + 1) = 5/4 whatever N is.
    Visible goal: the plain mean over all N outputs."""
    model = model_factory("tiny", use_depth=use_depth, legacy_mask_scale=legacy)
    cfg = model.config
    N, D, B = cfg.num_tokens, cfg.encoding_size, 2
    encoder = _encoder_as_before(cfg)
    encoder.load_state_dict(model.transformer.state_dict())  # F's layers, run without its mean
    g = torch.Generator().manual_seed(0)
    obs_tokens = torch.randn(B, cfg.context_size + 1, D, generator=g)
    depth = torch.randn(B, D, generator=g) if use_depth else None
    goal = torch.randn(B, D, generator=g)
    mask = torch.tensor([True, False])
    with torch.no_grad():
        cond = model.transformer(obs_tokens, depth, goal, mask)
        parts = [obs_tokens] + ([depth[:, None]] if use_depth else [])
        tokens = torch.cat(parts + [goal[:, None]], dim=1) + M.sinusoidal_positions(N, D)
        padding = torch.zeros(B, N, dtype=torch.bool)
        padding[0, -1] = True
        out = encoder(tokens, src_key_padding_mask=padding)
    factor = (cfg.context_size + 2) / (cfg.context_size + 1) if legacy else N / (N - 1)
    assert _close(cond[0], out[0, :-1].sum(0) / N * factor, atol=1e-5)
    assert _close(cond[1], out[1].mean(0), atol=1e-5)


# =============================================================================================
# 5. Shape contracts, preprocessing, the action space
# =============================================================================================


@pytest.mark.parametrize("preset", ["tiny", "small"])
@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_shape_contracts(model_factory, preset, variant):
    objective, use_depth = variant
    model = model_factory(preset, objective=objective, use_depth=use_depth)
    cfg = model.config
    B, S, D, T_a = 2, 3, cfg.encoding_size, cfg.len_traj_pred
    obs, goal_a, _ = _tiny_inputs(model, B)
    with torch.no_grad():
        cond = model.encode(obs, goal_a, torch.tensor([False, True]))
        assert cond.shape == (B, D)
        assert model.distance(cond).shape == (B,)
        samples = model.sample(cond, num_samples=S, steps=2)
        assert samples.shape == (B, S, T_a, 2) and bool(torch.isfinite(samples).all())

    model.train()
    batch = _loss_batch(cfg, B=3)
    losses = model.loss(batch)
    for name in ("loss", "action_loss", "dist_loss", "pose_loss"):
        assert losses[name].shape == () and bool(torch.isfinite(losses[name]))
    a, beta = cfg.alpha, cfg.goal_pose_weight
    total, action, dist, pose = (float(losses[k].detach()) for k in ("loss", "action_loss", "dist_loss", "pose_loss"))
    assert total == pytest.approx(a * dist + (1 - a) * action + beta * pose, rel=1e-5)
    losses.loss.backward()
    assert model.unet.final_conv[1].weight.grad is not None
    assert model.obs_encoder.proj.weight.grad is not None
    assert model.dist_head.network[0].weight.grad is not None
    if use_depth:  # h is frozen and stays in eval mode; its projection trains
        assert not model.depth.backbone.training
        assert all(p.grad is None and not p.requires_grad for p in model.depth.backbone.parameters())
        assert model.depth.proj.weight.grad is not None


def _normalised_value(v: int) -> torch.Tensor:
    mean, std = torch.tensor(M.IMAGENET_MEAN), torch.tensor(M.IMAGENET_STD)
    return ((v / 255.0 - mean) / std)[:, None, None]  # (3, 1, 1)


@pytest.mark.parametrize("hw", [(120, 160), (97, 61), (61, 97), (96, 96), (480, 640)])
def test_preprocess_shapes_and_normalisation(hw):
    frame = torch.full((*hw, 3), 100, dtype=torch.uint8)
    x = M.preprocess(frame)
    assert x.shape == (1, 3, 96, 96) and x.dtype == torch.float32
    assert _close(x[0], _normalised_value(100).expand(3, 96, 96), atol=1e-5)
    batch = M.preprocess(frame.numpy()[None].repeat(3, axis=0), image_size=(64, 48))
    assert batch.shape == (3, 3, 48, 64)


@pytest.mark.parametrize("hw,crop", [
    ((97, 61), ("rows", 25, 71)),  # too tall: 61 x round(61 * 3/4) = 46 rows kept from row 25
    ((120, 200), ("cols", 20, 180)),  # too wide: round(120 * 4/3) = 160 columns from column 20
])
def test_preprocess_centre_crops_to_4_by_3(hw, crop):
    """Everything outside the 4:3 centre crop is white; the crop is black, so the output is
    exactly normalised black."""
    frame = torch.full((*hw, 3), 255, dtype=torch.uint8)
    axis, lo, hi = crop
    if axis == "rows":
        frame[lo:hi] = 0
    else:
        frame[:, lo:hi] = 0
    x = M.preprocess(frame)
    assert _close(x[0], _normalised_value(0).expand(3, 96, 96), atol=1e-5)


def test_preprocess_rejects_bad_frames():
    with pytest.raises(ValueError, match="uint8"):
        M.preprocess(torch.zeros(96, 96, 3))
    with pytest.raises(ValueError, match="H, W, 3"):
        M.preprocess(torch.zeros(3, 96, 96, dtype=torch.uint8))


@pytest.mark.parametrize("variant", VARIANTS, ids=VARIANT_IDS)
def test_explicit_noise_reproduces_samples(tiny_models, variant):
    model = tiny_models[variant]
    cond = torch.randn(2, 32, generator=torch.Generator().manual_seed(0))
    noise = torch.randn(2, 4, 8, 2, generator=torch.Generator().manual_seed(1))
    a = model.sample(cond, num_samples=4, steps=3, noise=noise, generator=torch.Generator().manual_seed(2))
    b = model.sample(cond, num_samples=4, steps=3, noise=noise, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a, b)
    c = model.sample(cond, num_samples=4, steps=3, generator=torch.Generator().manual_seed(1))
    d = model.sample(cond, num_samples=4, steps=3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(c, d)
    with pytest.raises(ValueError, match="noise has shape"):
        model.sample(cond, num_samples=4, steps=3, noise=torch.zeros(2, 3, 8, 2))
    with pytest.raises(ValueError, match="noise has shape"):
        model.sample(cond, num_samples=4, steps=3, noise=torch.zeros(2, 4, 8))


def test_ddpm_generator_and_noise_reproduce_samples(tiny_models):
    """DDPM injects fresh noise at every step: noise plus a seeded generator reproduce a run."""
    model = tiny_models[("ddpm", False)]
    cond, noise = torch.zeros(2, 32), torch.randn(2, 4, 8, 2)
    a = model.sample(cond, num_samples=4, steps=3, noise=noise, generator=torch.Generator().manual_seed(5))
    b = model.sample(cond, num_samples=4, steps=3, noise=noise, generator=torch.Generator().manual_seed(5))
    c = model.sample(cond, num_samples=4, steps=3, noise=noise, generator=torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_samples_are_unnormalised_cumulative_waypoints(tiny_models):
    model = tiny_models[("cfm", True)]
    cond = torch.randn(2, 32, generator=torch.Generator().manual_seed(0))
    noise = torch.randn(2, 4, 8, 2, generator=torch.Generator().manual_seed(1))
    nd = model.sample(cond, num_samples=4, steps=2, noise=noise, return_normalized=True)
    wp = model.sample(cond, num_samples=4, steps=2, noise=noise)
    lo, hi = torch.tensor(model.config.action_min), torch.tensor(model.config.action_max)
    assert _close(wp, torch.cumsum((nd + 1) / 2 * (hi - lo) + lo, dim=-2), atol=1e-5)


def test_action_space_round_trip_and_range():
    lo, hi = (-2.5, -4.0), (5.0, 4.0)
    assert _close(M.normalize_deltas(torch.tensor([lo, hi]), lo, hi), torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    w = torch.cumsum(torch.rand(3, 8, 2, generator=torch.Generator().manual_seed(0)), dim=1)
    d = M.waypoints_to_deltas(w)
    assert _close(d[:, 0], w[:, 0]) and _close(d[:, 1:], w[:, 1:] - w[:, :-1])
    back = M.deltas_to_waypoints(M.unnormalize_deltas(M.normalize_deltas(d, lo, hi), lo, hi))
    assert _close(back, w, atol=1e-5)


def test_sinusoidal_positions_known_values():
    pe = M.sinusoidal_positions(6, 256)
    assert pe.shape == (1, 6, 256)
    assert _close(pe[0, 0, 0::2], torch.zeros(128)) and _close(pe[0, 0, 1::2], torch.ones(128))
    assert pe[0, 1, 0].item() == pytest.approx(math.sin(1.0), abs=1e-6)
    assert pe[0, 2, 1].item() == pytest.approx(math.cos(2.0), abs=1e-6)
    assert pe[0, 3, 2].item() == pytest.approx(math.sin(3 * 10000 ** (-2 / 256)), abs=1e-6)


# =============================================================================================
# 6. The paper configuration, part by part, against the upstream manifests
# =============================================================================================

# (our module, upstream second-level prefix, upstream part never used in the forward pass)
PAPER_PARTS = [
    ("obs_encoder.net", "vision_encoder.obs_encoder", "vision_encoder.obs_encoder._fc"),
    ("goal_encoder.net", "vision_encoder.goal_encoder", "vision_encoder.goal_encoder._fc"),
    ("obs_encoder.proj", "vision_encoder.compress_obs_enc", None),
    ("goal_encoder.proj", "vision_encoder.compress_goal_enc", None),
    ("transformer", "vision_encoder.sa_encoder", None),
    ("unet.down_modules", "noise_pred_net.down_modules", None),
    ("unet.mid_modules", "noise_pred_net.mid_modules", None),
    ("unet.up_modules", "noise_pred_net.up_modules", None),
    ("unet.final_conv", "noise_pred_net.final_conv", None),
    ("unet.diffusion_step_encoder", "noise_pred_net.diffusion_step_encoder", None),
    ("dist_head", "dist_pred_net.network", None),
    ("depth.proj", "vision_encoder.compress_depth_enc", None),
    ("depth.backbone", "vision_encoder.depth_encoder", None),
]
PART_CASES = [(name, part) for name in ("nomad", "flownav") for part in PAPER_PARTS
              if name == "flownav" or not part[0].startswith("depth.")]


@pytest.fixture(scope="module")
def paper_models():
    """The paper-sized NoMaD and FlowNav, built once (h with random weights, no warning)."""
    return {
        "nomad": FlowNav(FlowNavConfig.preset("paper", objective="ddpm", use_depth=False)),
        "flownav": FlowNav(FlowNavConfig.preset("paper")),
    }


def _manifest(upstream_dir: Path, name: str) -> list[tuple[str, list[int], str]]:
    return [tuple(e) for e in json.loads((upstream_dir / f"manifest_{name}.json").read_text())]


@pytest.mark.parametrize("name,part", PART_CASES, ids=[f"{n}-{p[0]}" for n, p in PART_CASES])
def test_paper_config_matches_upstream_part_by_part(upstream_dir, paper_models, record_property, name, part):
    """Within 2% per part (the spec). The build is in fact exact; the property `exact` says so."""
    ours_name, prefix, unused = part
    summary = json.loads((upstream_dir / "manifest_summary.json").read_text())[name]
    expected = summary["params_per_second_level"][prefix]
    if unused:
        expected -= summary["params_unused_in_forward"][unused]["numel"]
    # The summary agrees with the key/shape manifest itself.
    from_manifest = sum(math.prod(shape) for key, shape, _ in _manifest(upstream_dir, name)
                        if key.startswith(prefix + ".") and not (unused and key.startswith(unused + ".")))
    assert from_manifest == expected
    ours = M.count_parameters(paper_models[name].get_submodule(ours_name))
    record_property("ours", ours)
    record_property("upstream", expected)
    record_property("exact", ours == expected)
    assert abs(ours - expected) <= 0.02 * expected, f"{ours_name}: {ours} vs upstream {expected}"


@pytest.mark.parametrize("name", ["nomad", "flownav"])
def test_paper_total_matches_upstream_minus_unused(upstream_dir, paper_models, name):
    summary = json.loads((upstream_dir / "manifest_summary.json").read_text())[name]
    unused = sum(v["numel"] for v in summary["params_unused_in_forward"].values())
    expected = summary["total_params"] - unused
    ours = M.count_parameters(paper_models[name])
    assert abs(ours - expected) <= 0.02 * expected, f"{ours} vs {expected}"
    # About 19M upstream for NoMaD, of which 2 x 1.28M classifier and 0.79M template unused.
    trainable = M.count_parameters(paper_models[name], trainable_only=True)
    frozen_depth = 22_056_576 if name == "flownav" else 0
    assert trainable == ours - frozen_depth


def test_paper_preset_is_reference_section_1():
    c = FlowNavConfig.preset("paper")
    assert (c.image_size, c.context_size, c.len_traj_pred, c.encoding_size) == ((96, 96), 3, 8, 256)
    assert (c.obs_encoder, c.obs_encoder_width, c.obs_encoder_depth) == ("efficientnet-b0", 1.0, 1.0)
    assert (c.depth_hidden_size, c.depth_num_layers, c.depth_num_heads, c.depth_patch_size,
            c.depth_pretrain_size, c.depth_pool_size) == (384, 12, 6, 14, 518, 64)
    assert (c.mha_num_attention_heads, c.mha_num_attention_layers, c.mha_ff_dim_factor) == (4, 4, 4)
    assert (c.down_dims, c.kernel_size, c.n_groups, c.diffusion_step_embed_dim,
            c.cond_predict_scale) == ((64, 128, 256), 3, 8, 256, False)
    assert (c.num_diffusion_iters, c.alpha, c.goal_mask_prob) == (10, 1e-4, 0.5)
    assert (c.action_min, c.action_max) == ((-2.5, -4.0), (5.0, 4.0))
    assert c.num_tokens == 6 and FlowNavConfig.preset("paper", use_depth=False).num_tokens == 5


# =============================================================================================
# 7. Loading the official NoMaD / FlowNav checkpoints
# =============================================================================================

# Our names -> upstream names, written out here independently of model.py.
OURS_TO_UPSTREAM = [
    ("obs_encoder.net.", "vision_encoder.obs_encoder."),
    ("goal_encoder.net.", "vision_encoder.goal_encoder."),
    ("obs_encoder.proj.", "vision_encoder.compress_obs_enc."),
    ("goal_encoder.proj.", "vision_encoder.compress_goal_enc."),
    ("depth.proj.", "vision_encoder.compress_depth_enc.2."),
    ("transformer.", "vision_encoder.sa_encoder."),
    ("unet.", "noise_pred_net."),
    ("dist_head.", "dist_pred_net."),
]
# transformers Dinov2Backbone names -> original DINOv2 names (depth_anything_v2_vits.pth).
HF_TO_DINOV2_TOP = {
    "embeddings.cls_token": "cls_token",
    "embeddings.mask_token": "mask_token",
    "embeddings.position_embeddings": "pos_embed",
    "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
    "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
    "layernorm.weight": "norm.weight",
    "layernorm.bias": "norm.bias",
}
HF_TO_DINOV2_BLOCK = {
    "norm1.weight": "norm1.weight", "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight", "norm2.bias": "norm2.bias",
    "attention.o_proj.weight": "attn.proj.weight", "attention.o_proj.bias": "attn.proj.bias",
    "mlp.fc1.weight": "mlp.fc1.weight", "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight", "mlp.fc2.bias": "mlp.fc2.bias",
    "layer_scale1.lambda1": "ls1.gamma", "layer_scale2.lambda1": "ls2.gamma",
}
QKV = {"q_proj": 0, "k_proj": 1, "v_proj": 2}


def hf_to_dinov2(key: str) -> tuple[str, int | None]:
    """A Dinov2Backbone key -> (original key, which third of the fused qkv or None)."""
    if key in HF_TO_DINOV2_TOP:
        return HF_TO_DINOV2_TOP[key], None
    _, _, i, rest = key.split(".", 3)  # encoder.layer.<i>.<rest>
    if rest.startswith("attention.") and rest.split(".")[1] in QKV:
        _, proj, kind = rest.split(".")
        return f"blocks.{i}.attn.qkv.{kind}", QKV[proj]
    return f"blocks.{i}.{HF_TO_DINOV2_BLOCK[rest]}", None


def upstream_source(key: str, upstream: dict[str, torch.Tensor]) -> torch.Tensor:
    """The upstream tensor that our parameter `key` must hold after loading."""
    if key.startswith("depth.backbone."):
        orig, third = hf_to_dinov2(key[len("depth.backbone."):])
        value = upstream["vision_encoder.depth_encoder." + orig]
        return value if third is None else value.chunk(3, dim=0)[third]
    for ours, theirs in OURS_TO_UPSTREAM:
        if key.startswith(ours):
            return upstream[theirs + key[len(ours):]]
    raise KeyError(key)


def to_upstream(model: FlowNav) -> dict[str, torch.Tensor]:
    """Our state dict in the upstream layout (fused qkv, pos_enc, unused tensors included)."""
    out: dict[str, torch.Tensor] = {}
    qkv: dict[str, list] = {}
    for key, value in model.state_dict().items():
        if key.startswith("depth.backbone."):
            orig, third = hf_to_dinov2(key[len("depth.backbone."):])
            if third is None:
                out["vision_encoder.depth_encoder." + orig] = value.clone()
            else:
                qkv.setdefault(orig, [None] * 3)[third] = value
            continue
        for ours, theirs in OURS_TO_UPSTREAM:
            if key.startswith(ours):
                out[theirs + key[len(ours):]] = value.clone()
                break
        else:
            raise KeyError(key)
    for orig, parts in qkv.items():
        out["vision_encoder.depth_encoder." + orig] = torch.cat(parts, dim=0)
    D = model.config.encoding_size
    out["vision_encoder.positional_encoding.pos_enc"] = M.sinusoidal_positions(model.config.num_tokens, D)
    out["vision_encoder.obs_encoder._fc.weight"] = torch.randn(7, 3)  # unused upstream tensors
    out["vision_encoder.goal_encoder._fc.bias"] = torch.randn(7)
    out["vision_encoder.sa_layer.linear1.weight"] = torch.randn(4, D)
    return out


@pytest.fixture(scope="module")
def upstream_loaded(upstream_dir):
    """Random tensors with exactly the manifest keys and shapes, loaded with from_upstream."""
    loaded = {}
    for seed, (name, n_tokens) in enumerate([("nomad", 5), ("flownav", 6)]):
        g = torch.Generator().manual_seed(seed)
        state = {k: torch.randn(shape, generator=g) for k, shape, _ in _manifest(upstream_dir, name)}
        assert tuple(state["vision_encoder.positional_encoding.pos_enc"].shape) == (1, n_tokens, 256)
        state["vision_encoder.positional_encoding.pos_enc"] = M.sinusoidal_positions(n_tokens, 256)
        loaded[name] = (state, W.from_upstream(state))
    return loaded


@pytest.mark.parametrize("name", ["nomad", "flownav"])
def test_from_upstream_assigns_every_parameter(upstream_loaded, name):
    state, model = upstream_loaded[name]
    n_depth = sum(k.startswith("vision_encoder.depth_encoder.") for k in state)
    assert n_depth == (175 if name == "flownav" else 0)
    if name == "flownav":
        assert state["vision_encoder.depth_encoder.blocks.0.attn.qkv.weight"].shape == (3 * 384, 384)
    used = set()
    for key, value in model.state_dict().items():
        source = upstream_source(key, state)
        assert torch.equal(value, source), f"{key} was not assigned from the upstream tensor"
    for key in model.state_dict():
        if key.startswith("depth.backbone."):
            used.add("vision_encoder.depth_encoder." + hf_to_dinov2(key[len("depth.backbone."):])[0])
        else:
            used.update(t + key[len(o):] for o, t in OURS_TO_UPSTREAM if key.startswith(o))
    # Every upstream tensor is used except the documented unused ones and the buffer.
    unused = {k for k in state if k not in used}
    assert all(k.startswith(("vision_encoder.obs_encoder._fc.", "vision_encoder.goal_encoder._fc.",
                             "vision_encoder.sa_layer.")) or k == "vision_encoder.positional_encoding.pos_enc"
               for k in unused), sorted(unused)[:5]


def test_from_upstream_picks_the_variant(upstream_loaded):
    nomad, flownav = upstream_loaded["nomad"][1].config, upstream_loaded["flownav"][1].config
    assert (nomad.objective, nomad.use_depth, nomad.legacy_mask_scale) == ("ddpm", False, False)
    assert (flownav.objective, flownav.use_depth, flownav.legacy_mask_scale) == ("cfm", True, True)
    assert not upstream_loaded["flownav"][1].training


def test_from_upstream_rejects_an_unknown_key(upstream_loaded):
    state = dict(upstream_loaded["nomad"][0])
    state["vision_encoder.mystery_head.weight"] = torch.zeros(3)
    with pytest.raises(ValueError, match="vision_encoder.mystery_head.weight"):
        W.from_upstream(state)


@pytest.mark.parametrize("use_depth", [False, True])
def test_from_upstream_tiny_round_trip(tiny_models, use_depth):
    """Our tiny model written in the upstream layout loads back bit for bit."""
    model = tiny_models[("cfm" if use_depth else "ddpm", use_depth)]
    config = model.config
    loaded = W.from_upstream(to_upstream(model), config=config)
    assert loaded.config.legacy_mask_scale == use_depth
    ours, theirs = model.state_dict(), loaded.state_dict()
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)


def test_from_upstream_rejects_a_missing_key_naming_it(tiny_models):
    model = tiny_models[("ddpm", False)]
    state = to_upstream(model)
    del state["dist_pred_net.network.2.bias"]
    with pytest.raises(ValueError, match=r"missing from the checkpoint: .*dist_head\.network\.2\.bias"):
        W.from_upstream(state, config=model.config)


def test_from_upstream_rejects_wrong_pos_enc_and_depth_mismatch(tiny_models):
    model = tiny_models[("ddpm", False)]
    state = to_upstream(model)
    bad = dict(state, **{"vision_encoder.positional_encoding.pos_enc": torch.zeros(1, 5, 32)})
    with pytest.raises(ValueError, match="positional encoding"):
        W.from_upstream(bad, config=model.config)
    with pytest.raises(ValueError, match="use_depth"):
        W.from_upstream(state, config=FlowNavConfig.preset("tiny", objective="ddpm"))


def test_from_upstream_says_whether_shape_or_values_of_pos_enc_differ_and_by_how_much(tiny_models):
    model = tiny_models[("ddpm", False)]
    state = to_upstream(model)
    key = "vision_encoder.positional_encoding.pos_enc"
    off = model.transformer.pos_enc.clone()
    off[0, 3, 7] += 0.25
    n, shape = off.numel(), re.escape(str(tuple(off.shape)))
    with pytest.raises(ValueError, match=rf"^state dict: {re.escape(key)}: the shapes agree, {shape}, but the values "
                       r"differ from this config's sinusoidal positional encoding: max \|difference\| 0\.25 at "
                       rf"token 3, channel 7; 1 of {n} values differ by more than 1e-5$"):
        W.from_upstream(dict(state, **{key: off}), config=model.config)
    half = model.transformer.pos_enc[..., :16]
    with pytest.raises(ValueError, match=rf"^state dict: {re.escape(key)} has shape \(1, {off.shape[1]}, 16\), but "
                       rf"this config's positional encoding is {shape} \(1, num_tokens, encoding_size\)$"):
        W.from_upstream(dict(state, **{key: half}), config=model.config)
    off = model.transformer.pos_enc.clone()
    off[0, 0, 0] += 5e-6  # float32 rounding on another machine: accepted
    W.from_upstream(dict(state, **{key: off}), config=model.config)


def test_from_upstream_names_the_key_when_only_the_values_of_the_pos_enc_differ(upstream_loaded):
    """The issue's case: upstream NoMaD's (1, 5, 256) encoding (the manifest's shape) with other
    values was rejected as "(1, 5, 256) does not match (1, 5, 256)". The message is one line:
    it names the key, says the shapes agree and the values differ, and by how much."""
    key = "vision_encoder.positional_encoding.pos_enc"
    state = dict(upstream_loaded["nomad"][0])
    assert tuple(state[key].shape) == (1, 5, 256)
    state[key] = state[key] * 1.5  # sin / cos of other frequencies: every nonzero value off
    ours = M.sinusoidal_positions(5, 256)
    biggest = float((ours * 0.5).abs().max())  # 0.5 x max |sin|, |cos| over the grid
    with pytest.raises(ValueError) as caught:
        W.from_upstream(state)
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith(f"state dict: {key}: the shapes agree, (1, 5, 256), but the values differ")
    assert f"max |difference| {biggest:.3g} at token " in message
    assert "does not match" not in message


def test_dinov2_qkv_split_keeps_q_k_v_order():
    """Rows [0, d) of the fused attn.qkv are q, [d, 2d) k, [2d, 3d) v."""
    d = 4
    weight = torch.cat([torch.full((d, d), 1.0), torch.full((d, d), 2.0), torch.full((d, d), 3.0)])
    bias = torch.cat([torch.full((d,), 10.0), torch.full((d,), 20.0), torch.full((d,), 30.0)])
    out = W.dinov2_original_to_hf({"blocks.3.attn.qkv.weight": weight, "blocks.3.attn.qkv.bias": bias,
                                   "blocks.3.ls1.gamma": torch.ones(d), "pos_embed": torch.zeros(1, 5, d)})
    for proj, value in (("q_proj", 1.0), ("k_proj", 2.0), ("v_proj", 3.0)):
        assert torch.equal(out[f"encoder.layer.3.attention.{proj}.weight"], torch.full((d, d), value))
        assert torch.equal(out[f"encoder.layer.3.attention.{proj}.bias"], torch.full((d,), 10 * value))
    assert "encoder.layer.3.layer_scale1.lambda1" in out and "embeddings.position_embeddings" in out
    with pytest.raises(KeyError, match="head.weight"):
        W.dinov2_original_to_hf({"head.weight": torch.zeros(1)})


# =============================================================================================
# 8. The depth encoder h and its three sources
# =============================================================================================



@pytest.fixture(scope="module")
def depth_anything_folder(tmp_path_factory):
    """A tiny DepthAnythingForDepthEstimation matching the tiny preset's depth fields, saved."""
    folder = write_tiny_depth_anything(tmp_path_factory.mktemp("depth_anything_tiny"))
    return folder, load_depth_backbone_state(folder)


def test_depth_fields_from_source(depth_anything_folder):
    folder, _ = depth_anything_folder
    fields = W.depth_fields_from_source(str(folder))
    assert fields == dict(depth_hidden_size=32, depth_num_layers=2, depth_num_heads=2,
                          depth_patch_size=8, depth_pretrain_size=64, depth_source=str(folder))
    tiny = FlowNavConfig.preset("tiny")
    assert all(getattr(tiny, k) == v for k, v in fields.items() if k != "depth_source")


def test_depth_from_a_transformers_folder(depth_anything_folder):
    folder, saved = depth_anything_folder
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no random-init warning for a real source
        model = W.build(FlowNavConfig.preset("tiny", depth_source=str(folder))).eval()
    got = model.depth.backbone.state_dict()
    assert got.keys() == saved.keys()
    assert all(torch.equal(got[k], saved[k]) for k in saved)
    assert all(not p.requires_grad for p in model.depth.backbone.parameters())
    assert model.encode_depth(torch.randn(2, 3, 32, 32)).shape == (2, 32)


def test_depth_folder_with_another_architecture_raises_naming_the_field(depth_anything_folder):
    folder, _ = depth_anything_folder
    with pytest.raises(ValueError, match="depth_num_heads"):
        W.build(FlowNavConfig.preset("tiny", depth_num_heads=4, depth_source=str(folder)))


def test_depth_architecture_check_names_the_field(depth_anything_folder):
    """The check itself, on the saved config (independent of from_pretrained)."""
    from transformers import AutoConfig

    folder, _ = depth_anything_folder
    backbone_config = AutoConfig.from_pretrained(folder).backbone_config
    W._check_depth_architecture(FlowNavConfig.preset("tiny"), backbone_config, str(folder))
    with pytest.raises(ValueError, match="depth_num_layers"):
        W._check_depth_architecture(FlowNavConfig.preset("tiny", depth_num_layers=3), backbone_config, "x")


def _original_depth_anything_state(config: FlowNavConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors in the depth_anything_v2_vits.pth layout for the config's ViT."""
    from transformers import Dinov2Backbone

    shapes = Dinov2Backbone(M.depth_backbone_config(config)).state_dict()
    g = torch.Generator().manual_seed(seed)
    state: dict[str, torch.Tensor] = {}
    for key, value in shapes.items():
        orig, third = hf_to_dinov2(key)
        if third is None:
            state["pretrained." + orig] = torch.randn(value.shape, generator=g)
        elif third == 0:
            state["pretrained." + orig] = torch.randn((3 * value.shape[0], *value.shape[1:]), generator=g)
    state["depth_head.projects.0.weight"] = torch.randn(4, 8, 1, 1, generator=g)
    state["depth_head.scratch.output_conv2.0.bias"] = torch.randn(4, generator=g)
    return state


def test_depth_from_an_original_pth(tmp_path):
    config = FlowNavConfig.preset("tiny")
    state = _original_depth_anything_state(config)
    path = tmp_path / "depth_anything_v2_vits.pth"
    torch.save(state, path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model = W.build(FlowNavConfig.preset("tiny", depth_source=str(path))).eval()
    got = model.depth.backbone.state_dict()
    for key, value in got.items():
        orig, third = hf_to_dinov2(key)
        expected = state["pretrained." + orig]
        expected = expected if third is None else expected.chunk(3, dim=0)[third]
        assert torch.equal(value, expected), key
    q = got["encoder.layer.1.attention.q_proj.weight"]
    v = got["encoder.layer.1.attention.v_proj.weight"]
    assert torch.equal(q, state["pretrained.blocks.1.attn.qkv.weight"][:32])
    assert torch.equal(v, state["pretrained.blocks.1.attn.qkv.weight"][64:])

    # Wrapped in {"state_dict": ...} as some releases are: same result.
    torch.save({"state_dict": state}, tmp_path / "wrapped.pth")
    wrapped = W.build(FlowNavConfig.preset("tiny", depth_source=str(tmp_path / "wrapped.pth")))
    assert torch.equal(wrapped.depth.backbone.state_dict()["encoder.layer.1.attention.k_proj.weight"],
                       state["pretrained.blocks.1.attn.qkv.weight"][32:64])


def test_depth_pth_that_does_not_fit_raises(tmp_path):
    config = FlowNavConfig.preset("tiny")
    state = _original_depth_anything_state(config)
    del state["pretrained.blocks.1.mlp.fc2.bias"]
    torch.save(state, tmp_path / "short.pth")
    with pytest.raises(ValueError, match=r"encoder\.layer\.1\.mlp\.fc2\.bias"):
        W.build(FlowNavConfig.preset("tiny", depth_source=str(tmp_path / "short.pth")))
    torch.save({"model.weight": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="not a Depth-Anything-V2 checkpoint"):
        W.build(FlowNavConfig.preset("tiny", depth_source=str(tmp_path / "other.pth")))
    with pytest.raises(FileNotFoundError):
        W.build(FlowNavConfig.preset("tiny", depth_source=str(tmp_path / "absent.pth")))


def test_random_depth_warns_loudly():
    with pytest.warns(UserWarning, match="RANDOM") as record:
        W.build(FlowNavConfig.preset("tiny"))
    message = str(next(w.message for w in record if "RANDOM" in str(w.message)))
    assert "RANDOM INIT" in message and "!" * 40 in message
    # Building h only to overwrite it from a checkpoint does not warn.
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        FlowNav(FlowNavConfig.preset("tiny"))


def test_depth_tokenizer_stays_frozen_in_train_mode(model_factory):
    model = model_factory("tiny").train()
    assert model.training and model.depth.proj.training and not model.depth.backbone.training
    assert all(not p.requires_grad for p in model.depth.backbone.parameters())
    assert all(p.requires_grad for p in model.depth.proj.parameters())


# h's position embeddings: DINOv2's own resize of the pretraining grid (the released weights'),
# not transformers' fixed-size one.

def _dinov2_resize_by_definition(pos: torch.Tensor, x_shape: tuple, patch_size: int,
                                 offset: float = 0.1) -> torch.Tensor:
    """DINOv2's `interpolate_pos_encoding(x, w, h)` (Depth-Anything-V2's depth_anything_v2/dinov2.py),
    written out from its definition with its names. It unpacks `B, nc, w, h = x.shape`, so
    its `w` counts rows."""
    _, _, w, h = x_shape
    N = pos.shape[1] - 1
    dim = pos.shape[-1]
    w0, h0 = w // patch_size + offset, h // patch_size + offset
    sqrt_N = math.sqrt(N)
    sx, sy = float(w0) / sqrt_N, float(h0) / sqrt_N
    grid = pos[:, 1:].reshape(1, int(sqrt_N), int(sqrt_N), dim).permute(0, 3, 1, 2)
    grid = torch.nn.functional.interpolate(grid, scale_factor=(sx, sy), mode="bicubic", antialias=False)
    assert grid.shape[-2:] == (int(w0), int(h0))
    return torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, -1, dim)], dim=1)


@pytest.fixture(scope="module")
def vit_s_positions() -> torch.Tensor:
    """A random ViT-S/14 position-embedding grid: CLS + 37 x 37 patches (518 px), width 384."""
    return torch.randn(1, 1 + 37 * 37, 384, generator=torch.Generator().manual_seed(5))


@pytest.mark.parametrize("height, width", [(98, 98), (112, 112), (224, 224), (98, 126)])
def test_position_embeddings_are_resized_as_dinov2_resizes_them(vit_s_positions, height, width):
    """The project's resize, alone and inside h's embeddings, equals DINOv2's formula; (98, 126)
    pins the order of rows and columns."""
    expected = _dinov2_resize_by_definition(vit_s_positions, (1, 3, height, width), 14)
    got = M.dinov2_position_embeddings(vit_s_positions, height, width, 14)
    assert got.shape == (1, 1 + (height // 14) * (width // 14), 384)
    assert _close(got, expected, atol=1e-6)

    config = FlowNavConfig.preset("tiny", depth_hidden_size=384, depth_num_heads=6, depth_num_layers=1,
                                  depth_patch_size=14, depth_pretrain_size=518)
    from transformers import Dinov2Backbone

    embeddings = M.official_dinov2(Dinov2Backbone(M.depth_backbone_config(config))).embeddings
    with torch.no_grad():
        embeddings.position_embeddings.copy_(vit_s_positions)
        x = torch.randn(2, 3, height, width)
        tokens = embeddings(x)  # (2, 1 + patches, 384)
        patches = embeddings.patch_embeddings(x)
    cls = embeddings.cls_token.expand(2, -1, -1)
    assert _close(tokens, torch.cat([cls, patches], dim=1) + expected, atol=1e-5)


def test_the_official_resize_is_not_the_fixed_size_one_at_98(vit_s_positions):
    """At 98 x 98 (7 x 7 patches), DINOv2's scale factor (7 + 0.1) / 37 samples the grid at
    other points than transformers' size=(7, 7): the test above would fail with that resize."""
    from transformers import Dinov2Config
    from transformers.models.dinov2.modeling_dinov2 import Dinov2Embeddings

    ours = M.dinov2_position_embeddings(vit_s_positions, 98, 98, 14)
    grid = vit_s_positions[:, 1:].reshape(1, 37, 37, 384).permute(0, 3, 1, 2)
    fixed = torch.nn.functional.interpolate(grid, size=(7, 7), mode="bicubic", align_corners=False)
    fixed = torch.cat([vit_s_positions[:, :1], fixed.permute(0, 2, 3, 1).reshape(1, 49, 384)], dim=1)
    assert float((ours - fixed).abs().max()) > 0.05  # a unit-variance grid; ~0.06 for ViT-S weights
    assert torch.equal(ours[:, 0], fixed[:, 0])  # the class token's embedding is kept as it is

    transformers_own = Dinov2Embeddings(Dinov2Config(hidden_size=384, patch_size=14, image_size=518))
    with torch.no_grad():
        transformers_own.position_embeddings.copy_(vit_s_positions)
        before = transformers_own.interpolate_pos_encoding(torch.zeros(1, 50, 384), 98, 98)
    assert _close(before, fixed, atol=1e-6)  # what h computed before this resize


def test_the_pretraining_size_keeps_the_grid(vit_s_positions):
    """At 518 x 518 the grid is used as it is, as in DINOv2 (no resize by (37 + 0.1) / 37)."""
    assert M.dinov2_position_embeddings(vit_s_positions, 518, 518, 14) is vit_s_positions


def test_every_depth_source_resizes_as_dinov2(depth_anything_folder, tmp_path):
    """One code path: h from a transformers folder, an original .pth, random init, or built to
    be overwritten by a checkpoint, in the tiny, small and paper presets."""
    folder, _ = depth_anything_folder
    path = tmp_path / "depth_anything_v2_vits.pth"
    torch.save(_original_depth_anything_state(FlowNavConfig.preset("tiny")), path)
    models = [W.build(FlowNavConfig.preset("tiny", depth_source=str(folder))),
              W.build(FlowNavConfig.preset("tiny", depth_source=str(path))),
              FlowNav(FlowNavConfig.preset("tiny"))]
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=RANDOM_DEPTH_WARNING, category=UserWarning)
        models.append(W.build(FlowNavConfig.preset("tiny")))
        backbones = [W.load_depth_backbone(FlowNavConfig.preset(name)) for name in ("small", "paper")]
    backbones += [m.depth.backbone for m in models]
    assert all(isinstance(b.embeddings, M.DINOv2Embeddings) for b in backbones)
    assert M.official_dinov2(backbones[0]).embeddings is backbones[0].embeddings  # idempotent


# =============================================================================================
# 9. Golden tensors
# =============================================================================================

GOLDEN_VARIANTS = {"flownav": ("cfm", True), "nomad": ("ddpm", False)}


def _golden_outputs() -> dict[str, torch.Tensor]:
    """Tiny FlowNav (with depth) and NoMaD: seeded init, seeded inputs, eval mode, K = 2."""
    out: dict[str, torch.Tensor] = {}
    g = torch.Generator().manual_seed(2024)
    obs = torch.randn(2, 12, 32, 32, generator=g)
    goal = torch.randn(2, 3, 32, 32, generator=g)
    noise = torch.randn(2, 4, 8, 2, generator=g)
    goal_mask = torch.tensor([False, True])
    out.update({"inputs.obs": obs, "inputs.goal": goal, "inputs.noise": noise})
    for name, (objective, use_depth) in GOLDEN_VARIANTS.items():
        torch.manual_seed(0)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=RANDOM_DEPTH_WARNING, category=UserWarning)
            model = W.build(FlowNavConfig.preset("tiny", objective=objective, use_depth=use_depth)).eval()
        with torch.no_grad():
            cond = model.encode(obs, goal, goal_mask)
            out[f"{name}.cond"] = cond
            out[f"{name}.distance"] = model.distance(cond)
            # In the normalised action space (A_1, about [-1, 1]), where 1e-5 is well above
            # float32 rounding; waypoints are a fixed map of it (see
            # test_samples_are_unnormalised_cumulative_waypoints) and reach ~30 in size.
            out[f"{name}.samples"] = model.sample(cond, num_samples=4, steps=2, noise=noise,
                                                  generator=torch.Generator().manual_seed(7),
                                                  return_normalized=True)
    return {k: v.contiguous() for k, v in out.items()}


def make_goldens(path: str | Path = GOLDEN_PATH) -> Path:
    """Write the golden tensors that `test_golden_tensors` compares against.

    Regenerate only after a change that is MEANT to change the tiny model's outputs (or its
    seeded initialisation), and say so in the commit message:

        .venv/bin/python -c "from tests.test_model import make_goldens; make_goldens()"
        # or, with the package installed (pip install -e .): python tests/test_model.py

    Contents: tiny FlowNav (cfm, depth_source="random") and tiny NoMaD (ddpm, no depth), each
    built right after torch.manual_seed(0), in eval mode; seeded inputs (batch 2, the second
    goal masked); cond (2, 32), distance (2,) and normalised samples A_1 (2, 4, 8, 2) at K = 2
    with fixed noise (and, for DDPM, a generator seeded with 7).
    """
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(_golden_outputs(), str(path), metadata={
        "generator": "tests/test_model.py::make_goldens", "torch": torch.__version__})
    return path


def test_golden_tensors():
    from safetensors.torch import load_file

    assert GOLDEN_PATH.is_file(), f"{GOLDEN_PATH} is missing; see make_goldens' docstring"
    golden = load_file(str(GOLDEN_PATH))
    now = _golden_outputs()
    assert golden.keys() == now.keys()
    for key in sorted(k for k in golden if k.startswith("inputs.")):  # the RNG stream itself
        assert torch.equal(golden[key], now[key]), f"{key}: torch's seeded RNG changed"
    for key in sorted(k for k in golden if not k.startswith("inputs.")):
        diff = float((golden[key] - now[key]).abs().max())
        assert diff <= 1e-5, f"{key} moved by {diff:.3g} from the golden tensor"


# =============================================================================================
# 10. The config: validation, presets, YAML, upstream YAML
# =============================================================================================

# (field named in the error, overrides on the paper preset)
BAD_CONFIGS = [
    ("objective", {"objective": "flow"}),
    ("use_depth", {"use_depth": 1}),
    ("legacy_mask_scale", {"legacy_mask_scale": "yes"}),
    ("cond_predict_scale", {"cond_predict_scale": 0}),
    ("context_size", {"context_size": -1}),
    ("context_size", {"context_size": 2.0}),
    ("len_traj_pred", {"len_traj_pred": 0}),
    ("len_traj_pred", {"len_traj_pred": 6}),  # not divisible by the U-Net's 2**2 downsampling
    ("encoding_size", {"encoding_size": 0}),
    ("encoding_size", {"encoding_size": 254 + 1}),  # odd
    ("depth_hidden_size", {"depth_hidden_size": 0}),
    ("depth_num_layers", {"depth_num_layers": 0}),
    ("depth_num_heads", {"depth_num_heads": 0}),
    ("depth_num_heads", {"depth_num_heads": 5}),  # does not divide 384
    ("depth_patch_size", {"depth_patch_size": 0}),
    ("depth_pretrain_size", {"depth_pretrain_size": -518}),
    ("depth_pool_size", {"depth_pool_size": 0}),
    ("mha_num_attention_heads", {"mha_num_attention_heads": 0}),
    ("mha_num_attention_heads", {"mha_num_attention_heads": 3}),  # does not divide 256
    ("mha_num_attention_layers", {"mha_num_attention_layers": 0}),
    ("mha_ff_dim_factor", {"mha_ff_dim_factor": 1.5}),
    ("kernel_size", {"kernel_size": 0}),
    ("kernel_size", {"kernel_size": 4}),  # even
    ("n_groups", {"n_groups": 0}),
    ("n_groups", {"n_groups": 3}),  # does not divide 64
    ("diffusion_step_embed_dim", {"diffusion_step_embed_dim": True}),
    ("diffusion_step_embed_dim", {"diffusion_step_embed_dim": 255}),  # odd
    ("num_diffusion_iters", {"num_diffusion_iters": 0}),
    ("image_size", {"image_size": (96,)}),
    ("image_size", {"image_size": (4, 4)}),
    ("image_size", {"image_size": (96.0, 96)}),
    ("action_min", {"action_min": (1.0,)}),
    ("action_min", {"action_min": (6.0, 0.0)}),  # above action_max on x
    ("action_max", {"action_max": (5.0, -5.0)}),  # below action_min on y
    ("obs_encoder", {"obs_encoder": "resnet18"}),
    ("obs_encoder_width", {"obs_encoder_width": 0.0}),
    ("obs_encoder_depth", {"obs_encoder_depth": 5.0}),
    ("transformer_dropout", {"transformer_dropout": 1.0}),
    ("encoder_dropout", {"encoder_dropout": -0.1}),
    ("encoder_drop_connect", {"encoder_drop_connect": 1.0}),
    ("down_dims", {"down_dims": ()}),
    ("down_dims", {"down_dims": (64, 0)}),
    ("alpha", {"alpha": 1.5}),
    ("context_spacing", {"context_spacing": 0}),
    ("distance_offset", {"distance_offset": float("nan")}),
    ("distance_scale", {"distance_scale": 0.0}),
    ("distance_input_norm", {"distance_input_norm": 1}),
    ("distance_activation", {"distance_activation": "tanh"}),
    ("token_norm", {"token_norm": "yes"}),
    ("distance_scale", {"distance_scale": float("inf")}),
    ("goal_mask_prob", {"goal_mask_prob": -0.1}),
    ("goal_pose_weight", {"goal_pose_weight": -1.0}),
    ("goal_pose_weight", {"goal_pose_weight": float("nan")}),
    ("euler_convention", {"euler_convention": "rk4"}),
    ("ddpm_timestep_spacing", {"ddpm_timestep_spacing": "linspace"}),
    ("depth_source", {"depth_source": ""}),
]

BAD_TYPES = [
    ("image_size", {"image_size": 96}),
    ("down_dims", {"down_dims": 64}),
    ("action_min", {"action_min": -2.5}),
    ("alpha", {"alpha": "high"}),  # ('1e-4' is left to test_load_config_reads_alpha_...: coercing it is a fix too)
    ("obs_encoder_width", {"obs_encoder_width": "half"}),
]


@pytest.mark.parametrize("field,overrides", BAD_CONFIGS, ids=[f"{f}={list(o.values())[0]!r}" for f, o in BAD_CONFIGS])
def test_config_validation_names_the_field(field, overrides):
    pattern = "action_max" if field == "action_max" else rf"FlowNavConfig\.{field}="
    with pytest.raises(ValueError, match=pattern):
        FlowNavConfig.preset("paper", **overrides)


@pytest.mark.parametrize("field,overrides", BAD_TYPES, ids=[f"{f}={list(o.values())[0]!r}" for f, o in BAD_TYPES])
def test_config_wrong_types_raise_value_error_naming_the_field(field, overrides):
    with pytest.raises(ValueError, match=rf"FlowNavConfig\.{field}="):
        FlowNavConfig.preset("paper", **overrides)


def test_every_validated_field_has_a_bad_case():
    """Guard for this list: every field that validate() names is covered above."""
    import inspect
    import re

    source = inspect.getsource(FlowNavConfig.validate)
    named = set(re.findall(r'"([a-z_]+)"', source)) & {f.name for f in dataclasses.fields(FlowNavConfig)}
    covered = {field for field, _ in BAD_CONFIGS}
    assert named - covered == set()


def test_model_revalidates_a_mutated_config():
    config = FlowNavConfig.preset("tiny", use_depth=False)
    config.kernel_size = 4
    with pytest.raises(ValueError, match=r"FlowNavConfig\.kernel_size="):
        FlowNav(config)


def test_presets():
    for name in ("paper", "small", "tiny"):
        assert isinstance(FlowNavConfig.preset(name), FlowNavConfig)
    assert FlowNavConfig.preset("tiny", encoding_size=64).encoding_size == 64
    with pytest.raises(ValueError, match="huge"):
        FlowNavConfig.preset("huge")
    with pytest.raises(ValueError, match="encodng_size"):
        FlowNavConfig.preset("tiny", encodng_size=64)


@pytest.mark.parametrize("preset", ["paper", "small", "tiny"])
def test_yaml_round_trip(tmp_path, preset):
    config = FlowNavConfig.preset(preset, objective="ddpm", alpha=0.25, legacy_mask_scale=True)
    W.save_config(config, tmp_path / "c.yaml")
    assert W.load_config(tmp_path / "c.yaml") == config
    assert FlowNavConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="bogus"):
        FlowNavConfig.from_dict({**config.to_dict(), "bogus": 1})


UPSTREAM_NOMAD = {
    "project_name": "nomad", "run_name": "nomad", "use_wandb": True, "train": True,
    "batch_size": 256, "epochs": 100, "gpu_ids": [0], "num_workers": 12, "lr": 1e-4,
    "optimizer": "adamw", "clipping": False, "max_norm": 1.0, "scheduler": "cosine",
    "warmup": True, "warmup_epochs": 4, "cyclic_period": 10, "plateau_patience": 3,
    "plateau_factor": 0.5, "seed": 0,
    "model_type": "nomad", "vision_encoder": "nomad_vint", "encoding_size": 256,
    "obs_encoder": "efficientnet-b0", "attn_unet": False, "cond_predict_scale": False,
    "mha_num_attention_heads": 4, "mha_num_attention_layers": 4, "mha_ff_dim_factor": 4,
    "down_dims": [64, 128, 256], "num_diffusion_iters": 10, "goal_mask_prob": 0.5,
    "normalize": True, "context_type": "temporal", "context_size": 3, "alpha": 1e-4,
    "distance": {"min_dist_cat": 0, "max_dist_cat": 20},
    "action": {"min_dist_cat": 3, "max_dist_cat": 20},
    "len_traj_pred": 8, "learn_angle": False, "image_size": [96, 96], "goal_type": "image",
    "datasets": {"recon": {"data_folder": "/data/recon", "train": "/splits/recon/train/",
                           "test": "/splits/recon/test/", "end_slack": 3, "goals_per_obs": 1,
                           "negative_mining": True}},
    "print_log_freq": 100, "image_log_freq": 1000, "num_images_log": 8, "pairwise_test_freq": 0,
    "eval_fraction": 0.25, "wandb_log_freq": 10, "eval_freq": 1,
}
UPSTREAM_MODEL_KEYS = {"model_type", "vision_encoder", "encoding_size", "obs_encoder", "attn_unet",
                       "cond_predict_scale", "mha_num_attention_heads", "mha_num_attention_layers",
                       "mha_ff_dim_factor", "down_dims", "num_diffusion_iters", "goal_mask_prob",
                       "context_size", "alpha", "len_traj_pred", "image_size"}


def test_config_from_upstream_nomad_yaml():
    config, training = W.config_from_upstream(UPSTREAM_NOMAD)
    assert (config.objective, config.use_depth) == ("ddpm", False)
    assert config == FlowNavConfig.preset("paper", objective="ddpm", use_depth=False)
    assert training == {k: v for k, v in UPSTREAM_NOMAD.items() if k not in UPSTREAM_MODEL_KEYS}
    assert training["batch_size"] == 256 and "recon" in training["datasets"]

    flownav, _ = W.config_from_upstream({**UPSTREAM_NOMAD, "model_type": "flownav",
                                         "vision_encoder": "flownav_vint"})
    assert flownav.objective == "cfm"
    with pytest.raises(ValueError, match="frobnicate"):
        W.config_from_upstream({**UPSTREAM_NOMAD, "frobnicate": 3})
    with pytest.raises(ValueError, match="vision_encoder"):
        W.config_from_upstream({**UPSTREAM_NOMAD, "vision_encoder": "vint"})


def test_load_config_reads_an_upstream_file(tmp_path):
    import yaml

    (tmp_path / "nomad.yaml").write_text(yaml.safe_dump({**UPSTREAM_NOMAD, "alpha": 0.0001}))
    config = W.load_config(tmp_path / "nomad.yaml")
    assert (config.objective, config.alpha, config.down_dims) == ("ddpm", 1e-4, (64, 128, 256))


def test_load_config_reads_alpha_written_as_1e_minus_4(tmp_path):
    """Upstream configs write `alpha: 1e-4` and `lr: 1e-4`, which PyYAML (YAML 1.1) reads as
    strings. Accept either fix: coerce to float, or a ValueError naming alpha."""
    (tmp_path / "nomad.yaml").write_text(
        "model_type: nomad\nvision_encoder: nomad_vint\nencoding_size: 256\ncontext_size: 3\n"
        "len_traj_pred: 8\ndown_dims: [64, 128, 256]\nmha_num_attention_heads: 4\n"
        "alpha: 1e-4\nbatch_size: 256\nlr: 1e-4\n")
    try:
        config = W.load_config(tmp_path / "nomad.yaml")
    except ValueError as e:
        assert "alpha" in str(e)
    else:
        assert config.alpha == pytest.approx(1e-4)


if __name__ == "__main__":
    print(f"wrote {make_goldens()}")


def test_distance_head_normalisation_is_upstream_at_offset_0_scale_1():
    """f_d = offset + scale * MLP(c), and L_dist is measured in the MLP's units: with offset 0
    and scale 1 (upstream) the head and the loss are the raw ones; with the small preset's
    10 and 6 an untrained head starts near the labels' mean, and the loss is the raw squared
    error divided by scale^2."""
    torch.manual_seed(0)
    raw = FlowNav(FlowNavConfig.preset("tiny", use_depth=False))
    normed = FlowNav(FlowNavConfig.preset("tiny", use_depth=False, distance_offset=10.0,
                                          distance_scale=6.0))
    normed.load_state_dict(raw.state_dict())
    cond = torch.randn(5, raw.config.encoding_size)
    mlp = raw.dist_head.network(cond).squeeze(-1)
    assert torch.equal(raw.distance(cond), mlp)
    torch.testing.assert_close(normed.distance(cond), 10.0 + 6.0 * mlp)
    batch = {"obs": torch.randint(0, 255, (4, 12, 32, 32), dtype=torch.uint8),
             "goal": torch.randint(0, 255, (4, 3, 32, 32), dtype=torch.uint8),
             "actions": torch.randn(4, 8, 2), "distance": torch.tensor([0.0, 5.0, 12.0, 20.0]),
             "action_mask": torch.ones(4), "goal_mask": torch.tensor([False, False, True, False])}
    raw.eval(), normed.eval()
    torch.manual_seed(1)
    l_raw = raw.loss(batch)
    torch.manual_seed(1)
    l_norm = normed.loss(batch)
    with torch.no_grad():
        c = raw.encode(normalize_images(batch["obs"]), normalize_images(batch["goal"]), batch["goal_mask"])
        pred = raw.dist_head.network(c).squeeze(-1)
    visible = ~batch["goal_mask"]
    torch.testing.assert_close(l_raw.dist_loss, ((pred - batch["distance"])[visible] ** 2).mean())
    torch.testing.assert_close(l_norm.dist_loss,
                               ((pred - (batch["distance"] - 10.0) / 6.0)[visible] ** 2).mean())
    torch.testing.assert_close(l_norm.action_loss, l_raw.action_loss)


def test_running_standardize_known_answers():
    """Cumulative mean and variance over the first batches, constants to the gradient, frozen
    in eval mode, and the same function in training and evaluation."""
    norm = M.RunningStandardize(3)
    g = torch.Generator().manual_seed(0)
    batches = [torch.randn(8, 3, generator=g) * 4 + 10 for _ in range(3)]
    for b in batches:
        norm(b)
    means = torch.stack([b.mean(0) for b in batches])
    variances = torch.stack([b.var(0, unbiased=False) for b in batches])
    torch.testing.assert_close(norm.mean, means.mean(0))
    torch.testing.assert_close(norm.var, variances.mean(0))
    x = torch.randn(4, 3, generator=g, requires_grad=True)
    norm.eval()
    y = norm(x)
    torch.testing.assert_close(y, (x - norm.mean) / torch.sqrt(norm.var + norm.eps))
    y.sum().backward()
    torch.testing.assert_close(x.grad, (1 / torch.sqrt(norm.var + norm.eps)).expand(4, 3))
    assert int(norm.count) == 3  # eval mode left the estimates alone
    norm.train()
    norm(x[:1])  # one row has no spread: not an update
    assert int(norm.count) == 3


def test_standardised_distance_head_is_a_config_switch():
    plain = FlowNav(FlowNavConfig.preset("tiny", use_depth=False))
    normed = FlowNav(FlowNavConfig.preset("tiny", use_depth=False, distance_input_norm=True))
    assert plain.dist_head.input_norm is None and "dist_head.input_norm.mean" not in plain.state_dict()
    assert "dist_head.input_norm.mean" in normed.state_dict()
    assert FlowNavConfig.preset("small").distance_input_norm and not FlowNavConfig.preset("paper").distance_input_norm
    gelu = FlowNav(FlowNavConfig.preset("tiny", use_depth=False, distance_activation="gelu"))
    assert [type(m).__name__ for m in gelu.dist_head.network] == ["Linear", "GELU", "Linear", "GELU", "Linear"]
    assert [type(m).__name__ for m in plain.dist_head.network][1::2] == ["ReLU", "ReLU"]  # upstream


def test_encoder_regularisation_is_configured():
    model = FlowNav(FlowNavConfig.preset("tiny", use_depth=False, encoder_dropout=0.0, encoder_drop_connect=0.05))
    params = model.obs_encoder.net._global_params
    assert params.dropout_rate == 0.0 and params.drop_connect_rate == 0.05
    default = FlowNav(FlowNavConfig.preset("tiny", use_depth=False)).goal_encoder.net._global_params
    assert default.dropout_rate == 0.2 and default.drop_connect_rate == 0.2  # efficientnet-pytorch's B0


def test_token_norm_standardises_the_encoders_tokens():
    torch.manual_seed(0)
    model = FlowNav(FlowNavConfig.preset("tiny", use_depth=False, token_norm=True)).train()
    assert FlowNav(FlowNavConfig.preset("tiny", use_depth=False)).obs_encoder.norm is None  # upstream
    frames = torch.randn(16, 3, 32, 32)
    for _ in range(3):  # the running estimates settle on this batch
        model.encode_frames(frames)
    model.eval()
    with torch.no_grad():
        tokens = model.encode_frames(frames)  # (16, D)
    torch.testing.assert_close(tokens.mean(0), torch.zeros(tokens.shape[1]), atol=0.2, rtol=0)
    assert 0.5 < float(tokens.std(0).mean()) < 1.5


@pytest.mark.parametrize("objective", ["cfm", "ddpm"])
def test_guidance_extrapolates_from_the_masked_field(tiny_models, objective):
    """Classifier-free guidance (model.guided): w = 1 is the plain conditional sampler, w = 0
    the masked context's; one Euler step is affine in v, so at K = 1 the guided waypoints lie
    on the line through both, w of the way from the masked ones: 2 * goal - masked at w = 2.
    DDPM (same noise, same draws) is checked at w = 1 and w = 0."""
    model = tiny_models[(objective, True)]
    obs, goal = make_inputs(model.config, batch=2, seed=5)
    with torch.no_grad():
        cond = model.encode(obs, goal, torch.tensor([False, False]))
        masked = model.encode(obs, None)
    noise = torch.randn(2, 8, model.config.len_traj_pred, 2, generator=torch.Generator().manual_seed(0))

    def draw(c, K=1, **kw):
        return model.sample(c, 8, K, noise=noise, generator=torch.Generator().manual_seed(1), **kw)

    plain, unguided = draw(cond), draw(masked)
    assert (plain - unguided).abs().max() > 1e-3  # the goal changes the samples
    torch.testing.assert_close(draw(cond, guidance=1.0, cond_masked=masked), plain)
    torch.testing.assert_close(draw(cond, guidance=0.0, cond_masked=masked), unguided, atol=1e-5, rtol=1e-5)
    if objective == "cfm":
        torch.testing.assert_close(draw(cond, guidance=2.0, cond_masked=masked), 2 * plain - unguided,
                                   atol=1e-4, rtol=1e-4)
        two_steps = draw(cond, K=2, guidance=2.0, cond_masked=masked)
        assert (two_steps - (2 * draw(cond, K=2) - draw(masked, K=2))).abs().max() > 1e-4  # not the samples' mix
    with pytest.raises(ValueError, match="needs cond_masked"):
        draw(cond, guidance=3.0)
    with pytest.raises(ValueError, match=r"guidance=-1\.0"):
        draw(cond, guidance=-1.0, cond_masked=masked)
