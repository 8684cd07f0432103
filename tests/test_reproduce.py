"""`reproduce` end to end on the tiny config: every stage, the report's numbers against the
records they come from, reruns that skip finished stages, and publishing."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import warnings

import pytest
import torch

from flownav_minimal import reproduce as R
from flownav_minimal.closed_loop import EpisodeConfig, summarise
from flownav_minimal.model import SYSTEMS
from flownav_minimal.sim.sample import scene_seeds
from flownav_minimal.weights import load_checkpoint, load_flownav, save_release

from .conftest import write_tiny_dataset, write_tiny_depth_anything

DEFAULT_STEADINESS = (EpisodeConfig().choose, EpisodeConfig().robot.smoothing_s)


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    root = tmp_path_factory.mktemp("reproduce")
    plan = R.Plan(data=str(write_tiny_dataset(root / "data")),
                  depth_prior=str(write_tiny_depth_anything(root / "prior")),
                  preset="tiny", model_overrides={"image_size": (96, 96)}, epochs=1, batch_size=4,
                  table_k=2, depth_ks=(1, 2), offline_ks=(1, 2), offline_batches=1, latency_ks=(1, 2),
                  latency_repeats=1, latency_rounds=2, episodes=1, recover_episodes=1, scene_seeds=(501,),
                  explore_time=2.0,
                  time_limit_factor=0.0, steadiness=(("first", 0.0), DEFAULT_STEADINESS), steadiness_k=1,
                  guidance=(1.0, 4.0), untuned_seeds=(502,))
    out = root / "out"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = R.run(plan, out)
    return plan, out, report, caught


# What Python shows a user by default (its filters hide these in library code).
HIDDEN_BY_DEFAULT = (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning)


def test_a_run_warns_about_nothing_a_newcomer_would_have_to_read(done):
    """Every stage, the depth prior's loading included, with every warning recorded: none that
    Python would print (no UserWarning or FutureWarning), so `demo` and `reproduce` need no
    blanket filter."""
    shown = [f"{w.category.__name__}: {w.message} ({w.filename}:{w.lineno})" for w in done[3]
             if not issubclass(w.category, HIDDEN_BY_DEFAULT)]
    assert not shown, shown


def _row(text: str, heading: str, system: str) -> str:
    section = text.split(heading, 1)[1].split("\n## ", 1)[0]
    return next(line for line in section.splitlines() if line.startswith(f"| {system} |"))


@pytest.mark.parametrize("base", [R.Plan.demo, R.Plan.full])
def test_table_iv_names_the_papers_hardware_as_the_paper_does(base, tmp_path):
    """The paper (Sec. V-C, Deployment): "The inference runs on an NVIDIA RTX A500 laptop GPU."
    The report's Table IV note, written from no records (cheap), and the committed RESULTS.md
    say so; neither names another GPU."""
    plan = base(data=str(R.REPO / "data" / "sample" / "gnm"))
    text = R.write_report(plan, R.Timings(tmp_path / "timings.json"), {}, [], [], "figures", 0)
    note = text.split("## Table IV", 1)[1].split("\n## ", 1)[0]
    assert "The paper ran its inference on an NVIDIA RTX A500 laptop GPU" in note
    results = (R.REPO / "RESULTS.md").read_text()
    assert "NVIDIA RTX A500 laptop GPU" in results.split("## Table IV", 1)[1].split("\n## ", 1)[0]
    for doc in (text, results):
        assert "3060" not in doc


def test_every_stage_writes_its_output(done):
    plan, out, report, _ = done
    assert len(json.loads((out / "closed_loop" / "flownav_navigate_untuned.json").read_text())) == 1
    assert "- In 1 scene no setting was chosen on (502, 1 run), FlowNav at K=2 reaches" in report.read_text()
    for system in SYSTEMS:
        name = R.RUN_NAMES[system]
        assert R.training_done(out / name)
        assert (out / "offline" / f"{name}.json").is_file()
        for mode in R.MODES:
            records = json.loads((out / "closed_loop" / f"{name}_{mode}.json").read_text())
            assert {r["K"] for r in records} == set(plan.closed_loop_ks(system))
        recover = json.loads((out / "closed_loop" / f"{name}_recover.json").read_text())
        assert [(r["mode"], r["K"]) for r in recover] == [("recover", plan.table_k)]
    assert {r["system"] for r in json.loads((out / "latency.json").read_text())} == set(SYSTEMS)
    for figure in ("losses.png", "quality_vs_K.png", "compare_K.png", "rollout_flownav_navigate_K1.png",
                   "rollout_nomad_explore_K2.png"):
        assert (out / "figures" / figure).stat().st_size > 1000
    text = report.read_text()
    for link in re.findall(r"\]\((figures/[^)]+)\)", text):
        assert (out / link).is_file(), link


def test_the_tables_hold_the_recorded_numbers(done):
    plan, out, report, _ = done
    text = report.read_text()
    for heading in ("## Table I", "## Table II", "## Table III", "## Table IV", "## Offline metrics",
                    "## The goals"):
        assert heading in text
    records = [r for system in SYSTEMS for mode in R.MODES for r in json.loads(
        (out / "closed_loop" / f"{R.RUN_NAMES[system]}_{mode}.json").read_text())]
    rows = summarise(records)
    for system in SYSTEMS:
        nav = R._rate(rows, system, "navigate", 2)
        exp = R._rate(rows, system, "explore", 2)
        row = _row(text, "## Table I", system)
        assert f"| {R._ci(nav, 'success')} | {R._ci(nav, 'collisions_per_run')} | " in row
        assert R._ci(exp, "collisions_per_run") in row
    for system in ("NoMaD-with-depth", "FlowNav"):
        row = _row(text, "## Table II", system)
        assert R._ci(R._rate(rows, system, "navigate", 1), "success") in row
    fnav = R._rate(rows, "FlowNav", "navigate", 2)  # the robot's own goal rule, beside the success
    assert (f"FlowNav K=2 {fnav['stop_rule_success']:.2f} (success above {fnav['success']:.2f})") in text
    assert "What the robots ran into at K = 2" in text or "No collision events at K = 2" in text
    latency = {(r["system"], r["task"], r["K"]): r for r in json.loads((out / "latency.json").read_text())}
    for r in latency.values():  # timed as bench times: round-robin rounds, each with its own roof
        assert len(r["rounds"]) == 2 and r["macs"] > 0
        ratios = [x["ms_median"] / (r["macs"] / x["macs_per_s"] * 1e3) for x in r["rounds"]]
        assert min(ratios) - 0.01 <= r["now_over_floor"] <= max(ratios) + 0.01
    one, two = latency[("FlowNav", "explore", 1)], latency[("FlowNav", "explore", 2)]
    assert two["macs"] > one["macs"]  # one more U-Net evaluation per sample
    assert (f"| {one['ms_median']:.1f} ({one['now_over_floor']:.1f}x) | {two['ms_median']:.1f} "
            f"({two['now_over_floor']:.1f}x) |") in _row(text, "## Table IV", "FlowNav | explore")
    offline = json.loads((out / "offline" / "nomad.json").read_text())
    assert f"| NoMaD | navigation | 1 | {offline[0]['min_ade']:.3f} |" in text
    recover = summarise([r for system in SYSTEMS for r in json.loads(
        (out / "closed_loop" / f"{R.RUN_NAMES[system]}_recover.json").read_text())])
    for r in recover:  # the near-miss table: the system's rate, the expert's, the gate
        assert (f"| {r['system']} | {r['K']} | 1 | {R._ci(r, 'success')} | {r['expert_success']:.2f} | "
                f"{R._ci(r, 'collisions_per_run')} | {'passes' if r['success'] >= R.RECOVER_GATE else 'FAILS'}"
                in _row(text, "## Near-miss recovery", r["system"]))
    fk2 = R._rate(rows, "FlowNav", "navigate", 2)
    assert f"**{'met' if fk2['success'] >= 0.75 else 'not met'}**" in text


def test_the_steadiness_table_compares_each_choice_on_the_same_routes(done):
    """FlowNav navigates the held-out routes once per (sample choice, smoothing) of the plan;
    the report's table holds each setting's success, collisions and dw beside the expert's,
    marks the default, and says whether the default's dw is above the expert's."""
    plan, out, report, _ = done
    records = json.loads((out / "closed_loop" / "flownav_steadiness.json").read_text())
    settings = [(r["choose"], r["smoothing_s"]) for r in records]
    assert settings == [tuple(s) for s in plan.steadiness]  # 1 scene x 1 episode each
    assert {(r["mode"], r["K"], r["system"]) for r in records} == {("navigate", 1, "FlowNav")}
    assert len({r["expert_dw_per_tick"] for r in records}) == 1  # the same route for each setting
    section = report.read_text().split("## Steadiness", 1)[1].split("\n## ", 1)[0]
    for r in records:
        row = summarise([r])[0]
        is_default = "yes" if (r["choose"], r["smoothing_s"]) == DEFAULT_STEADINESS else ""
        assert (f"| {r['choose']} | {r['smoothing_s']:g} | 1 | {R._ci(row, 'success')} | "
                f"{R._ci(row, 'collisions_per_run')} | {row['dw_per_tick']:.3f} | "
                f"{row['expert_dw_per_tick']:.3f} | {is_default} |" in section)
    default = summarise([records[-1]])[0]
    verdict = "no larger." if default["dw_per_tick"] <= default["expert_dw_per_tick"] else "LARGER:"
    assert f"dw is {default['dw_per_tick']:.3f} against the expert's {default['expert_dw_per_tick']:.3f}: {verdict}" \
        in section
    assert R.Plan.demo().steadiness == () and ("first", 0.0) in R.Plan.full().steadiness
    assert DEFAULT_STEADINESS in R.Plan.full().steadiness and ("mean", 0.35) in R.Plan.full().steadiness


def test_the_guidance_table_compares_each_weight_on_the_same_routes(done):
    """FlowNav navigates the held-out routes once per guidance weight of the plan, each run
    recording its weight; the report's table holds each weight's success, collisions, major
    collisions and dw, and marks the default."""
    plan, out, report, _ = done
    records = json.loads((out / "closed_loop" / "flownav_guidance.json").read_text())
    assert [r["guidance"] for r in records] == list(plan.guidance)  # 1 scene x 1 episode each
    assert {(r["mode"], r["K"], r["system"]) for r in records} == {("navigate", 1, "FlowNav")}
    assert len({r["expert_dw_per_tick"] for r in records}) == 1  # the same route for each weight
    section = report.read_text().split("## Classifier-free guidance", 1)[1].split("\n## ", 1)[0]
    for r in records:
        row = summarise([r])[0]
        default = "yes" if r["guidance"] == EpisodeConfig().guidance else ""
        assert (f"| {r['guidance']:g} | 1 | {R._ci(row, 'success')} | {R._ci(row, 'collisions_per_run')} | "
                f"{int(bool(r['major_collisions']))} of 1 | {row['dw_per_tick']:.3f} | "
                f"{row['expert_dw_per_tick']:.3f} | {default} |" in section)
    assert R.Plan.demo().guidance == () and R.Plan.full().guidance[0] == 1.0


def test_a_shared_warmup_is_trained_once_and_starts_every_systems_joint_stage(tmp_path, monkeypatch):
    """Plan.shared_warmup: OUT/goal_warmup trains the distance warm-up's steps alone; each
    system's run is the joint stage (Plan.steps minus the warm-up), its goal pathway from the
    warm-up's checkpoint (`init_goal`, whose semantics tests/test_train.py checks)."""
    plan = R.Plan(data=str(write_tiny_dataset(tmp_path / "data")), depth_prior=None, preset="tiny",
                  systems=("NoMaD", "FlowNav-without-depth"), steps=5, distance_warmup_steps=2, shared_warmup=True,
                  warmup_flip_prob=0.5, flip_prob=0.25, warmup_batch_size=2, lr_warmup_steps=1, batch_size=4,
                  save_every=100)
    out = tmp_path / "out"
    given = []
    real = R.Trainer

    def trainer(*args, **kwargs):
        given.append((args[3].name, kwargs.get("init_goal")))
        return real(*args, **kwargs)

    monkeypatch.setattr(R, "Trainer", trainer)
    R.train_warmup(plan, out)
    warm = R.resolve_checkpoint(out / R.WARMUP_RUN)
    assert load_checkpoint(warm).meta["step"] == 2
    stages = {r["stage"] for r in R.read_metrics(out / R.WARMUP_RUN / "metrics.jsonl", "train")}
    assert stages == {"distance warm-up"}
    warmup_config = R.load_run_config(out / R.WARMUP_RUN / "config.yaml")[1]
    assert (warmup_config.flip_prob, warmup_config.scheduler) == (0.5, "constant")  # the warm-up's only
    assert warmup_config.batch_size == 2  # Plan.warmup_batch_size
    for system in plan.systems:
        run_dir = R.train_system(plan, system, out)
        assert load_checkpoint(R.resolve_checkpoint(run_dir)).meta["step"] == 3
        assert R.training_seconds(run_dir) > 0  # what the report's timings read
        assert "distance warm-up" not in {r["stage"] for r in R.read_metrics(run_dir / "metrics.jsonl", "train")}
        joint_config = R.load_run_config(run_dir / "config.yaml")[1]
        assert (joint_config.flip_prob, joint_config.scheduler) == (0.25, "half_cosine")  # Plan.flip_prob
        assert joint_config.batch_size == 4  # the systems keep batch_size
    assert given == [(R.WARMUP_RUN, None), ("nomad", warm), ("flownav_nodepth", warm)]
    text = R.write_report(plan, R.Timings(tmp_path / "timings.json"), {}, [], [], "figures", 0)
    assert "trained once and shared by every system's run" in text and "L_pose, batch 2)" in text


def test_closed_loop_data_trains_each_system_again_from_its_first_pass(tmp_path, monkeypatch):
    """Plan.dagger_scenes: the first run (OUT/first_pass/<run>) drives the training scenes, the
    expert's hand-overs land in OUT/dagger/<run>, and the system's run OUT/<run> trains on the
    data plus them (goals_per_obs Plan.dagger_weight), its goal pathway from the first run;
    the report says what the first run did; a rerun trains and collects nothing again."""
    plan = R.Plan(data=str(write_tiny_dataset(tmp_path / "data")), depth_prior=None, preset="tiny",
                  model_overrides={"image_size": (96, 96)}, systems=("FlowNav-without-depth",), steps=5,
                  batch_size=4, table_k=2, offline_ks=(2,), offline_batches=1, latency_ks=(2,), latency_repeats=1,
                  episodes=1, recover_episodes=0, scene_seeds=(501,), oracle=False, steadiness=(),
                  explore_time=2.0, time_limit_factor=0.0, dagger_scenes=(1000, 1001), dagger_weight=3)
    out = tmp_path / "out"
    given = []
    real = R.Trainer

    def trainer(*args, **kwargs):
        given.append((args[3].relative_to(out).as_posix(), kwargs.get("init_goal"), str(args[2])))
        return real(*args, **kwargs)

    monkeypatch.setattr(R, "Trainer", trainer)
    report = R.run(plan, out)
    first = R.resolve_checkpoint(out / R.FIRST_PASS / "flownav_nodepth")
    data = out / R.DAGGER / "flownav_nodepth.yaml"
    assert given == [("first_pass/flownav_nodepth", None, plan.data), ("flownav_nodepth", first, str(data))]
    totals = json.loads((out / R.DAGGER / "flownav_nodepth" / "totals.json").read_text())
    assert totals["scenes"] == 2 and totals["trajectories"]["train"] >= 1
    specs = {s.name: s for s in R.load_data_config(data)["train"]}
    assert specs["synthetic"].goals_per_obs == 1 and specs["dagger_flownav_nodepth"].goals_per_obs == 3
    samples = R.training_samples(out / "flownav_nodepth")
    assert samples > R.training_samples(out / R.FIRST_PASS / "flownav_nodepth")
    text = report.read_text()
    line = next(x for x in text.splitlines() if x.startswith("- Closed-loop data (DAgger"))
    reached = totals["outcomes"].get("success", 0)
    assert "2 training scenes (1000, 1001)" in line and f"reached the goal in {reached} of 2" in line
    assert f"{totals['trajectories']['train']:,} hand-overs" in line
    R.run(plan, out)
    log = out / R.DAGGER / "flownav_nodepth" / "episodes.jsonl"
    assert len(given) == 2 and len(log.read_text().splitlines()) == 2
    # a finished run alone (a release's folder, `--from-releases`): no first pass, no collection
    adopted = tmp_path / "adopted"
    shutil.copytree(out / "flownav_nodepth", adopted / "flownav_nodepth")
    R.run(plan, adopted)
    assert len(given) == 2 and not (adopted / R.FIRST_PASS).exists() and not (adopted / R.DAGGER).exists()
    assert "| train FlowNav-without-depth |" in (adopted / "RESULTS.md").read_text()


def test_a_warmup_under_the_gate_stops_the_run_before_any_joint_stage(tmp_path, capsys):
    """Plan.warmup_gate: after the shared warm-up, its check (f_d on g's token, train and test
    splits) is printed and kept in OUT/goal_warmup; a test R^2 under the gate ends the run in
    one line naming the warm-up's folder, with no system trained. The tiny warm-up's R^2 is at
    most 1, under a gate of 2; with no gate the check is measured alone."""
    plan = R.Plan(data=str(write_tiny_dataset(tmp_path / "data")), depth_prior=None, preset="tiny",
                  systems=("FlowNav-without-depth",), steps=3, distance_warmup_steps=2, shared_warmup=True,
                  lr_warmup_steps=1, batch_size=4, save_every=100, warmup_gate=2.0)
    out = tmp_path / "out"
    with pytest.raises(R.ReproduceError) as failed:
        R.run(plan, out)
    message = str(failed.value)
    assert "\n" not in message and str(out / R.WARMUP_RUN) in message and "Plan.warmup_gate 2" in message
    check = json.loads((out / R.WARMUP_RUN / R.WARMUP_CHECK).read_text())
    assert check["step"] == 2 and check["n_train"] == check["n_test"] > 0
    assert f"test {check['test_r2']:.2f} ({check['n_test']})" in capsys.readouterr().out
    assert not (out / R.RUN_NAMES["FlowNav-without-depth"]).exists()
    assert R.warmup_gate_failure(dataclasses.replace(plan, warmup_gate=None), out, check) is None
    assert R.warmup_gate_failure(dataclasses.replace(plan, warmup_gate=check["test_r2"]), out, check) is None
    assert R.Plan.full().warmup_gate == 0.25
    text = R.write_report(plan, R.Timings(tmp_path / "timings.json"), {}, [], [], "figures", 0, warmup_check=check)
    assert f"f_d on g's token explained {check['test_r2']:.2f} of the test split's distance variance" in text
    assert "against the gate of 2." in text


@pytest.mark.parametrize("dagger_scenes", [(), (1000,)])
def test_a_warmup_is_not_trained_again_once_every_system_it_feeds_is(tmp_path, monkeypatch, capsys, dagger_scenes):
    """Run folders of trained systems without the warm-up's run (folders made from release
    files, say): `run` goes on to the evaluation without training the warm-up, and reports
    the warm-up's check where OUT/goal_warmup keeps it. With closed-loop data the warm-up
    feeds the first passes only: once they are trained, `run` goes on to collect with them."""
    plan = R.Plan(data=str(write_tiny_dataset(tmp_path / "data")), depth_prior=None, preset="tiny",
                  systems=("FlowNav-without-depth",), steps=5, distance_warmup_steps=2, shared_warmup=True,
                  lr_warmup_steps=1, batch_size=4, save_every=100, warmup_gate=0.25, dagger_scenes=dagger_scenes)
    out = tmp_path / "out"
    R.train_warmup(plan, out)
    R.train_system(plan, "FlowNav-without-depth", out)
    shutil.rmtree(out / R.WARMUP_RUN)
    check = {"step": 2, "train_r2": 0.5, "n_train": 8, "test_r2": 0.4, "n_test": 8}
    R._write_json(out / R.WARMUP_RUN / R.WARMUP_CHECK, check)

    class Evaluating(Exception):
        pass

    def evaluate(run_dir):
        raise Evaluating(run_dir)

    monkeypatch.setattr(R, "train_warmup", lambda *args: pytest.fail("the warm-up was trained again"))
    monkeypatch.setattr(R, "load_trained", evaluate)  # the first step after training (or collecting)
    with pytest.raises(Evaluating):
        R.run(plan, out)
    assert "distance R^2 train 0.50 (8 samples), test 0.40 (8)" in capsys.readouterr().out
    (out / R.WARMUP_RUN / R.WARMUP_CHECK).unlink()  # no check kept: none reported, none needed
    with pytest.raises(Evaluating):
        R.run(plan, out)
    assert "warm-up check" not in capsys.readouterr().out


def test_ddpm_systems_are_also_measured_with_the_trailing_spacing(done):
    """Offline, a DDPM system's K table is taken twice: under its own (leading, upstream's)
    spacing and under "trailing", which starts from pure noise at every K; the report names
    those rows, and a CFM system has none."""
    plan, out, report, _ = done
    records = json.loads((out / "offline" / "nomad.json").read_text())
    baseline = [r for r in records if r.get("spacing_baseline")]
    assert sorted((r["mode"], r["K"]) for r in baseline) == sorted(
        (r["mode"], r["K"]) for r in R.own_spacing(records))
    assert {r["ddpm_spacing"] for r in baseline} == {"trailing"}
    assert {r["ddpm_spacing"] for r in R.own_spacing(records)} == {"leading"}
    assert not any("ddpm_spacing" in r for r in json.loads((out / "offline" / "flownav.json").read_text()))
    text = report.read_text()
    assert "| NoMaD, trailing spacing | navigation | 1 |" in text and "fair few-step DDPM baseline" in text


def test_a_rerun_skips_finished_stages(done):
    plan, out, report, _ = done
    checkpoints = {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")}
    results = {p: p.read_bytes() for p in (out / "closed_loop").glob("*.json")}
    before = json.loads((out / "timings.json").read_text())
    R.run(plan, out)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")} == checkpoints
    assert {p: p.read_bytes() for p in (out / "closed_loop").glob("*.json")} == results
    after = json.loads((out / "timings.json").read_text())
    assert all(after["seconds"][k] == v for k, v in before["seconds"].items() if k != "figures")
    assert after["estimated"] == []


def test_a_run_folder_with_other_settings_is_refused(done):
    plan, out, _, _ = done
    with pytest.raises(R.ReproduceError, match=r"nomad holds a run with other settings \(training.epochs\)"):
        R.run(dataclasses.replace(plan, epochs=2), out)


def test_publish_writes_results_figures_and_release_checkpoints(done, tmp_path):
    plan, out, report, _ = done
    written = R.publish(out, report, repo=tmp_path)
    text = (tmp_path / "RESULTS.md").read_text()
    links = re.findall(r"\]\(([^)]+\.png)\)", text)
    assert links and all(link.startswith("data/sample/results/") and (tmp_path / link).is_file() for link in links)
    records = tmp_path / "data" / "sample" / "results" / "records"
    published = (records / "flownav_navigate.json").read_bytes()
    assert published == (out / "closed_loop" / "flownav_navigate.json").read_bytes()
    assert (records / "offline_nomad.json").is_file() and (records / "latency.json").is_file()
    assert (records / "metrics_nomad.jsonl").read_bytes() == (out / "nomad" / "metrics.jsonl").read_bytes()
    assert (records / "diagnostics_flownav.json").read_bytes() == (out / "diagnostics" / "flownav.json").read_bytes()
    for system, filename in R.RELEASES.items():
        path = tmp_path / "data" / "sample" / "checkpoints" / filename
        assert path in written and path.stat().st_size < R.RELEASE_LIMIT_BYTES
        meta = load_checkpoint(path).meta
        run_meta = load_checkpoint(R.resolve_checkpoint(out / R.RUN_NAMES[system])).meta
        assert meta["system"] == system and meta["step"] == meta["total_steps"]  # a finished run's
        assert {k: meta[k] for k in R.RUN_META} == {k: run_meta[k] for k in R.RUN_META}
        released, trained = load_flownav(path), R.load_trained(out / R.RUN_NAMES[system])
        cond = torch.zeros(1, trained.config.encoding_size)
        noise = torch.randn(1, 4, trained.config.len_traj_pred, 2, generator=torch.Generator().manual_seed(0))
        a = released.sample(cond, 4, 2, noise=noise, generator=torch.Generator().manual_seed(1))
        b = trained.sample(cond, 4, 2, noise=noise, generator=torch.Generator().manual_seed(1))
        assert torch.allclose(a, b, atol=5e-2)


def test_the_shipped_checkpoints_are_evaluated_without_training(done, tmp_path, monkeypatch):
    """--from-releases: run folders made from `publish`'s release files are finished runs, so
    `run` trains nothing and goes on to evaluate the release weights, the training logs beside
    them; a missing release, or one whose header does not say its training finished, is named."""
    plan, out, report, _ = done
    R.publish(out, report, repo=tmp_path)
    folder, records = tmp_path / "data" / "sample" / "checkpoints", tmp_path / "data" / "sample" / "results" / "records"
    (records / "metrics_goal_warmup.jsonl").write_text('{"step": 1}\n')  # as a shared warm-up's log
    again = tmp_path / "again"
    R.adopt_releases(folder, again, plan.systems, records=records)
    assert (again / R.WARMUP_RUN / "metrics.jsonl").read_text() == '{"step": 1}\n'
    for system in plan.systems:
        run_dir = again / R.RUN_NAMES[system]
        assert R.training_done(run_dir)
        assert (run_dir / "metrics.jsonl").read_bytes() == (out / R.RUN_NAMES[system] / "metrics.jsonl").read_bytes()
        released, adopted = load_flownav(folder / R.RELEASES[system]).state_dict(), R.load_trained(run_dir).state_dict()
        assert all(torch.equal(released[k], adopted[k]) for k in released)

    class Evaluating(Exception):
        pass

    def offline(*args):
        raise Evaluating()

    monkeypatch.setattr(R, "Trainer", lambda *args, **kwargs: pytest.fail("a release was trained"))
    monkeypatch.setattr(R, "offline_metrics", offline)  # the first stage after training
    with pytest.raises(Evaluating):
        R.run(plan, again)
    # publishing what was evaluated (main's --from-releases) keeps the release files as they were
    shipped = {p.name: p.read_bytes() for p in folder.iterdir()}
    written = R.publish(out, report, repo=tmp_path, releases=False)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == shipped and not set(written) & set(folder.iterdir())
    with pytest.raises(R.ReproduceError, match="nowhere/nomad_small.safetensors: no such file"):
        R.adopt_releases(tmp_path / "nowhere", tmp_path / "x", ("NoMaD",))
    save_release(tmp_path / "nomad_small.safetensors", R.load_trained(out / "nomad"))  # no training record
    with pytest.raises(R.ReproduceError, match=r"its header has no \['step', 'total_steps'\]"):
        R.adopt_releases(tmp_path, tmp_path / "x", ("NoMaD",))


def test_timings_keep_measured_stages_and_mark_estimates(tmp_path):
    timings = R.Timings(tmp_path / "timings.json")
    timings.run("train A", lambda: None, done=True, estimate=lambda: 12.5)  # adopted: estimated
    timings.run("offline A", lambda: None)  # measured
    again = R.Timings(tmp_path / "timings.json")
    assert again.seconds["train A"] == 12.5 and again.estimated == ["train A"]
    again.run("train A", lambda: None, done=True, estimate=lambda: 99.0)  # skipped: kept as it was
    assert again.seconds["train A"] == 12.5 and again.estimated == ["train A"]
    again.run("train A", lambda: None)  # run here: measured, no longer an estimate
    assert R.Timings(tmp_path / "timings.json").estimated == []
    # a stage's own record (a resumed run's checkpoint counts every session) wins over the
    # wall time of this session's part, and over an estimate
    again.run("train B", lambda: None, recorded=lambda: 3600.0)
    again.run("train C", lambda: None, done=True, estimate=lambda: 5.0, recorded=lambda: 60.0)
    again.run("train D", lambda: None, done=True, estimate=lambda: 5.0, recorded=lambda: None)
    kept = R.Timings(tmp_path / "timings.json")
    assert [kept.seconds[s] for s in ("train B", "train C", "train D")] == [3600.0, 60.0, 5.0]
    assert kept.estimated == ["train D"]
    (tmp_path / "old.json").write_text('{"train A": 7.0}')  # the first layout keeps its records
    assert R.Timings(tmp_path / "old.json").seconds == {"train A": 7.0}


def test_two_processes_over_one_folder_keep_each_others_stage_times(tmp_path):
    path = tmp_path / "timings.json"
    R.Timings(path).run("data", lambda: None, done=True, estimate=lambda: 40.0)
    a, b = R.Timings(path), R.Timings(path)  # reproduce --systems A, and --systems B, at once
    a.run("train A", lambda: None, recorded=lambda: 3000.0)
    b.run("train B", lambda: None, done=True, estimate=lambda: 2000.0)
    a.run("offline A", lambda: None, done=True, estimate=lambda: 50.0)
    b.run("data", lambda: None, done=True)  # skipped: kept as it was
    kept = R.Timings(path)
    assert kept.seconds == {"data": 40.0, "train A": 3000.0, "train B": 2000.0, "offline A": 50.0}
    assert sorted(kept.estimated) == ["data", "offline A", "train B"]


def test_each_stage_says_what_to_expect_and_what_it_took(tmp_path, capsys):
    timings = R.Timings(tmp_path / "timings.json", {"train A": 255.0})
    timings.run("train A", lambda: None)
    timings.run("offline A", lambda: None)
    timings.run("offline A", lambda: None, done=True)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "stage train A: running, about 4 min 15 s"
    assert lines[1].startswith("stage train A: took ") and lines[2] == "stage offline A: running"
    assert lines[4] == "stage offline A: done before, reusing its output"
    assert [R._duration(s) for s in (44.6, 60, 5858.4)] == ["45 s", "1 min", "1 h 37 min"]
    assert set(R.Plan.demo().expected_seconds) >= {"train FlowNav", "diagnostics FlowNav"}


def test_unknown_system_is_named():
    import argparse

    args = argparse.Namespace(systems="FlowNav,NoMaDD", epochs=None, episodes=None, scene_seeds=None)
    with pytest.raises(R.ReproduceError, match="unknown \\['NoMaDD'\\]"):
        R.plan_from_args(args, R.Plan.full)


def test_diagnostics_gate_the_closed_loop_and_oracle_runs_are_reported(done, capsys):
    plan, out, report, _ = done
    text = report.read_text()
    assert "## Diagnostics: what navigation rests on" in text
    for system in SYSTEMS:
        name = R.RUN_NAMES[system]
        diags = json.loads((out / "diagnostics" / f"{name}.json").read_text())
        assert [d["split"] for d in diags] == ["train", "test"]
        test = diags[1]
        cells = R.Diagnostics(**test)
        assert f"| {system} | test | {cells.distance_cell()} | {cells.goal_gain_cell()} |" in text
        assert test["goal_observations"] > 0 and len(test["goal_gain_interval"]) == 2
        oracle = json.loads((out / "closed_loop" / f"{name}_navigate_oracle.json").read_text())
        assert {r["localisation"] for r in oracle} == {"oracle"}
    assert "Navigation with oracle localisation" in text
    failed = R.print_gates("FlowNav", json.loads((out / "diagnostics" / "flownav.json").read_text()))
    printed = capsys.readouterr().out
    assert ("FAILS" in printed) == bool(failed)  # an untrained tiny model fails them


def test_the_full_plan_meets_the_episode_counts():
    plan = R.Plan.full()
    assert plan.generate[0] == (0, 192, 8) and sum(train for _, train, _ in plan.generate) >= 192
    # the closed loop runs in held-out scenes alone
    train_scenes = {s for seed, train, test in plan.generate for s in scene_seeds(seed, train, test)[0]}
    test_scenes = {s for seed, train, test in plan.generate for s in scene_seeds(seed, train, test)[1]}
    # in the generating seeds' held-out ranges (1000 seed + 500 + i), the recorded test split among them
    held_out = {s for seed, _, _ in plan.generate for s in scene_seeds(seed, 0, 500)[1]}
    assert len(plan.seeds()) >= 5 and set(plan.seeds()) <= held_out and test_scenes <= set(plan.seeds())
    assert not set(plan.seeds()) & train_scenes
    assert 0 < plan.distance_warmup_steps < plan.steps and R.Plan.demo().distance_warmup_steps == 0
    assert plan.episodes * len(plan.seeds()) >= 24
    assert R.Plan.demo().generate == ()  # the demo trains on data/sample as it is
    # closed-loop data only in training scenes: never in a held-out one the closed loop measures
    assert plan.dagger_scenes and set(plan.dagger_scenes) <= train_scenes and not R.Plan.demo().dagger_scenes
    # the untuned scenes: none trained on, measured in, or used to compare variants (2500-2547)
    untuned = set(plan.untuned_seeds)
    assert len(untuned) >= 16 and not R.Plan.demo().untuned_seeds
    assert not untuned & (train_scenes | test_scenes | set(plan.dagger_scenes) | set(range(2500, 2548)))


def test_generated_training_set_is_make_sample_parts_in_one_data_yaml(tmp_path):
    """Two make-sample seeds: both training splits, both test splits, and a second call that
    keeps the parts it finds."""
    path = R.generate_data(tmp_path / "data", ((0, 1, 1), (1, 1, 1)))
    specs = R.load_data_config(path)
    assert [s.name for s in specs["train"]] == ["sim_seed0", "sim_seed1"]
    assert [s.name for s in specs["test"]] == ["sim_seed0", "sim_seed1"]
    assert all(s.waypoint_spacing == 4 for s in specs["train"])
    scenes = json.loads((tmp_path / "data" / "seed1" / "scenes.json").read_text())
    assert [e["seed"] for e in scenes["train"]] == [1000] and [e["seed"] for e in scenes["test"]] == [1500]
    stamp = (tmp_path / "data" / "seed0" / "scenes.json").stat().st_mtime_ns
    assert R.generate_data(tmp_path / "data", ((0, 1, 1), (1, 1, 1))) == path
    assert (tmp_path / "data" / "seed0" / "scenes.json").stat().st_mtime_ns == stamp
    made_otherwise = r"seed0 was made with .* \(1, 1, 0.0\), this plan asks for \(1, 1, 0.5\)"
    with pytest.raises(R.ReproduceError, match=made_otherwise):
        R.generate_data(tmp_path / "data", ((0, 1, 1), (1, 1, 1)), close_calls=0.5)


def test_the_hits_table_counts_collision_events_per_run_by_what_was_hit():
    """hits_lines: events per run by category at Table I's K, per system and mode; oracle runs,
    other Ks and records without the count are left out."""
    plan = R.Plan(systems=("NoMaD", "FlowNav"), table_k=10)
    rec = dict(K=10, localisation="model")
    closed = [{**rec, "system": "FlowNav", "mode": "navigate", "hits": {"glass": 1, "wall": 2}},
              {**rec, "system": "FlowNav", "mode": "navigate", "hits": {}},
              {**rec, "system": "FlowNav", "mode": "navigate", "localisation": "oracle", "hits": {"box": 5}},
              {**rec, "system": "FlowNav", "mode": "navigate", "K": 2, "hits": {"box": 5}},
              {**rec, "system": "NoMaD", "mode": "explore", "localisation": None, "hits": {"wall": 3}},
              {**rec, "system": "NoMaD", "mode": "navigate"}]  # made before the count existed
    lines = R.hits_lines(plan, closed)
    assert lines[2] == "| system | mode | runs | glass | wall |"
    assert "| FlowNav | navigate | 2 | 0.50 | 1.00 |" in lines
    assert "| NoMaD | explore | 1 | 0.00 | 3.00 |" in lines
    assert not any(line.startswith("| NoMaD | navigate") for line in lines)
    assert R.hits_lines(plan, closed[-1:]) == []
    assert R.hits_lines(plan, [closed[1]]) == ["No collision events at K = 10 in these runs.", ""]


def test_a_missed_navigation_target_is_explained_from_the_records():
    """miss_lines: the failed runs' major collisions and what they hit, the oracle's rate set
    against the real one's interval, and the test split's goal gain; nothing when the target
    is met."""
    run = dict(system="FlowNav", mode="navigate", K=2, localisation="model")
    wins = [{**run, "success": True, "major_collisions": 0, "hits": {}}] * 6
    losses = [{**run, "success": False, "major_collisions": 1, "hits": {"wall": 1, "glass": 1}},
              {**run, "success": False, "major_collisions": 1, "hits": {"wall": 2}},
              {**run, "success": False, "major_collisions": 0, "hits": {}}] * 2
    oracle = [{**run, "localisation": "oracle", "success": True}] * 20
    test = dict(split="test", distance_r2=0.5, goal_gain=0.08, localisation=0.9, K=2, observations=10, queries=10,
                goal_gain_turning=0.02, goal_gain_interval=(0.03, 0.13), goal_observations=600)
    lines = R.miss_lines(wins + losses + oracle, {"FlowNav": [test]})
    assert lines[0].startswith("FlowNav at K=2 succeeds in 6 of 12 navigation runs, 0.25 short of 0.75. "
                               "Of its 6 failed runs, 4 had a major collision")
    assert lines[0].endswith("by what was hit: wall 6, glass 2;")
    assert lines[1] == ("with the subgoal chosen from the true position (oracle) it succeeds in 20 of 20: better "
                        "beyond the intervals, so localisation costs it runs;")  # [0.84, 1] against [0.25, 0.75]
    assert "8.0% [3.0, 13.0] of 600 (the gate asks 10%), and by 2.0% where the goal lies round a turn" in lines[2]
    assert R.miss_lines(wins * 5 + losses[:3], {}) == []  # 30 of 33 = 0.91: the target is met
    lines = R.miss_lines(wins + losses + oracle[:8] + [{**oracle[0], "success": False}] * 4, {})
    assert lines[1].endswith("8 of 12: not better beyond the intervals, so localisation is not what it mainly lacks;")
    assert len(lines) == 2  # no diagnostics, no goal-gain line
    starts = [{"system": "FlowNav", "mode": "recover", "K": 10, "success": False, "expert_success": True}] * 4
    lines = R.miss_lines(wins + losses, {}, recover=starts + [{**starts[0], "system": "NoMaD", "success": True}])
    assert lines[1] == ("from near-miss starts (5-15 cm short of an obstacle, facing it) it gets away without a "
                        "collision in 0 of 4 at K=10, the expert in 4 of 4: a near miss ends its run in a collision;")


def test_depth_lowers_collisions_only_where_the_intervals_separate():
    def row(system, mode, mean, half, path=5.0, per_metre_half=0.01):
        return {"system": system, "mode": mode, "K": 10, "success": 0.5, "success_ci": (0.3, 0.7),
                "collisions_per_run": mean, "collisions_per_run_ci": (mean - half, mean + half),
                "path_length_m": path, "collisions_per_metre": mean / path,
                "collisions_per_metre_ci": (mean / path - per_metre_half, mean / path + per_metre_half)}

    rows = [row("NoMaD-with-depth", "navigate", 0.54, 0.31), row("NoMaD", "navigate", 0.67, 0.28),
            row("NoMaD-with-depth", "explore", 0.5, 0.1), row("NoMaD", "explore", 1.5, 0.2)]
    line = next(x for x in R.goal_lines(R.Plan(), rows, 100) if x.startswith("- Collisions per run at K=10, NoMaD"))
    assert "navigate 0.54 [0.23, 0.85] against 0.67 [0.39, 0.95] (the intervals overlap: not resolved);" in line
    assert ("explore 0.50 [0.40, 0.60] against 1.50 [1.30, 1.70] (fewer), over 5.0 against 5.0 m driven a run: "
            "per metre 0.10 [0.09, 0.11] against 0.30 [0.29, 0.31] (fewer)") in line
    # fewer collisions a run from driving a third as far: per metre driven the two are alike
    rows[2] = row("NoMaD-with-depth", "explore", 0.5, 0.1, path=5.0 / 3, per_metre_half=0.05)
    line = next(x for x in R.goal_lines(R.Plan(), rows, 100) if x.startswith("- Collisions per run at K=10, NoMaD"))
    assert ("(fewer), over 1.7 against 5.0 m driven a run: per metre 0.30 [0.25, 0.35] against 0.30 [0.29, 0.31] "
            "(the intervals overlap: not resolved)") in line


def test_the_untuned_scenes_are_checked_against_the_held_out_interval():
    def row(success, ci, episodes=48):
        return {"system": "FlowNav", "mode": "navigate", "K": 2, "episodes": episodes, "success": success,
                "success_ci": ci, "collisions_per_run": 0.2, "collisions_per_run_ci": (0.1, 0.3)}

    plan = R.Plan(untuned_seeds=tuple(range(4500, 4516)))
    held_out = [row(0.75, (0.61, 0.85))]
    inside = next(x for x in R.goal_lines(plan, held_out, 100, untuned=row(0.65, (0.50, 0.77)))
                  if x.startswith("- In 16 scenes"))
    assert inside == ("- In 16 scenes no setting was chosen on (4500-4515, 48 runs), FlowNav at K=2 reaches "
                      "0.65 [0.50, 0.77]: inside the held-out interval [0.61, 0.85], so the held-out rate "
                      "carries to new scenes.")
    lines = R.goal_lines(plan, held_out, 100, untuned=row(0.40, (0.27, 0.54)))
    assert any("OUTSIDE the held-out interval [0.61, 0.85], 0.21 under its lower end" in x for x in lines)
    assert "Where these numbers disagree with the paper, the likely reasons are:" in lines
    assert not any(x.startswith("- In 16 scenes") for x in R.goal_lines(plan, held_out, 100))


def test_the_untuned_comparison_names_the_rates_routes_and_crashes():
    def run(success, route, crash=False):
        return {"success": success, "route_length_m": route, "major_collisions": int(crash)}

    held = [run(True, 3.0), run(True, 4.0), run(True, 5.0), run(False, 6.0, crash=True)]
    untuned = [run(False, 3.5, crash=True), run(True, 4.5), run(False, 7.0), run(False, 9.0, crash=True)]
    line = R.untuned_comparison(untuned, held)
    # the median held-out route is 4.5 m: held 2 of 2 within it, untuned 1 of 2 (3.5 and 4.5 m)
    assert line == ("1 of 4 against 3 of 4 held out (Fisher's exact test p = 0.49); its routes are 6.00 m "
                    "long on average against 4.50 m, 2 of its runs against 1 end at a major collision, and on "
                    "routes up to the held-out median (4.50 m) it reaches 1 of 2 against 2 of 2.")
    assert R.untuned_comparison([], held) == ""
    plan = R.Plan(untuned_seeds=(4500,))
    row = {"system": "FlowNav", "mode": "navigate", "K": 2, "episodes": 4, "success": 0.75,
           "success_ci": (0.61, 0.85), "collisions_per_run": 0.2, "collisions_per_run_ci": (0.1, 0.3)}
    out = R.goal_lines(plan, [row], 100, untuned={**row, "success": 0.25, "success_ci": (0.05, 0.7)},
                       untuned_why=line)
    assert any(x.startswith("- In 1 scene ") and x.endswith(line) for x in out)


def test_fisher_exact_matches_the_textbook_tables():
    from flownav_minimal.closed_loop import fisher_exact
    assert fisher_exact(3, 3, 0, 3) == pytest.approx(0.1)  # [[3, 0], [0, 3]]: 2 / 20
    assert fisher_exact(1, 2, 1, 2) == pytest.approx(1.0) and fisher_exact(0, 0, 0, 5) == 1.0
    assert fisher_exact(1, 10, 9, 10) == pytest.approx(0.0011, abs=1e-4)
    with pytest.raises(ValueError, match="fisher_exact: 4 of 3"):
        fisher_exact(4, 3, 0, 1)


def test_scene_span_names_runs_of_consecutive_seeds():
    assert R.scene_span([*range(1500, 1508), *range(500, 508)]) == "500-507, 1500-1507"
    assert R.scene_span([3, 5]) == "3, 5" and R.scene_span([1000, 1001]) == "1000, 1001"
    assert R.scene_span([7, 1, 2, 3, 9, 9]) == "1-3, 7, 9" and R.scene_span([502]) == "502"


def test_training_cost_sums_each_systems_training_stages():
    plan = R.Plan(systems=("NoMaD", "FlowNav"), dagger_scenes=(1000,))
    seconds = {"warm-up (shared)": 1260.0, "train NoMaD (first pass)": 3072.0, "collect NoMaD": 1283.0,
               "train NoMaD": 4054.7, "train FlowNav (first pass)": 2994.6, "collect FlowNav": float("nan"),
               "train FlowNav": 4116.6, "offline NoMaD": 300.0}
    (line, _) = R.training_cost_lines(plan, seconds)
    assert line == ("Training per system (the wall time of its stages above): NoMaD 2.3 h (first pass 0.85, "
                    "collect 0.36, second pass 1.13); FlowNav 2.0 h (first pass 0.83, second pass 1.14); and "
                    "the warm-up shared by all, 0.35 h. The aim is about 1.5 h per system on 2 cores.")
    assert R.training_cost_lines(plan, {"offline NoMaD": 300.0}) == []
