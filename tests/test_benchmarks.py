"""The benchmark scripts' own logic that needs no GPU: counting the kernels of an optimized HLO module, the
MPC benchmarks' random discretizer, the kernel counter's compiler options, the suite's cases."""

import argparse
import os

import jax
import jax.numpy as jnp
import pytest

from benchmarks.aot_kernels import compiler_option, count_launches, parse_hlo

# A hand-made module in the optimized-HLO text form: the entry runs 1 kernel, then a 3-trip loop whose body
# launches 2 kernels, a 5-trip inner loop (body: 1 fusion inside a command-buffer call, 1 custom call) and a
# conditional (branches of 2 and 4 kernels); loop conditions launch 1 kernel per test.
HLO = """HloModule m, is_scheduled=true

%fused_a (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %n = f32[4]{0} negate(%p)
}

%command_buffer (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %f = f32[4]{0} fusion(%p), kind=kLoop, calls=%fused_a
}

%inner_body (t: (s32[], f32[4])) -> (s32[], f32[4]) {
  %t = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%t), index=0
  %x = f32[4]{0} get-tuple-element(%t), index=1
  %c = f32[4]{0} call(%x), to_apply=%command_buffer
  %g = f32[4]{0} custom-call(%c), custom_call_target="__cublas$gemm"
  ROOT %r = (s32[], f32[4]{0}) tuple(%i, %g)
}

%cond (t: (s32[], f32[4])) -> pred[] {
  %t = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%t), index=0
  %k = s32[] constant(5)
  ROOT %lt = pred[] compare(%i, %k), direction=LT
}

%small (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  %a = f32[4]{0} fusion(%p), kind=kLoop, calls=%fused_a
  ROOT %b = f32[4]{0} fusion(%a), kind=kLoop, calls=%fused_a
}

%big (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  %a = f32[4]{0} fusion(%p), kind=kLoop, calls=%fused_a
  %b = f32[4]{0} fusion(%a), kind=kLoop, calls=%fused_a
  %c = f32[4]{0} copy(%b)
  ROOT %d = f32[4]{0} fusion(%c), kind=kLoop, calls=%fused_a
}

%outer_body (t: (s32[], f32[4])) -> (s32[], f32[4]) {
  %t = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%t), index=0
  %x = f32[4]{0} get-tuple-element(%t), index=1
  %y = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_a
  %s = f32[4]{0} sort(%y), dimensions={0}, to_apply=%fused_a
  %w = (s32[], f32[4]{0}) while(%t), condition=%cond, body=%inner_body, backend_config={"known_trip_count":{"n":"5"}}
  %b = s32[] get-tuple-element(%w), index=0
  %z = f32[4]{0} conditional(%b, %s, %s), branch_computations={%small, %big}
  ROOT %r = (s32[], f32[4]{0}) tuple(%i, %z)
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %e = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_a
  %fs = ((f32[4]{0}), f32[4]{0}, u32[]) fusion-start(%x), kind=kLoop, calls=%fused_a
  %fd = f32[4]{0} fusion-done(%fs)
  %z = s32[] constant(0)
  %t = (s32[], f32[4]{0}) tuple(%z, %e)
  %w = (s32[], f32[4]{0}) while(%t), condition=%cond, body=%outer_body, backend_config={"known_trip_count":{"n":"3"}}
  ROOT %o = f32[4]{0} get-tuple-element(%w), index=1
}
"""


def test_kernel_count_of_a_hand_made_module():
    comps = parse_hlo(HLO)
    assert sum(comps["outer_body"].kernels.values()) == 2  # the fusion and the sort; while/conditional are free
    assert dict(comps["cond"].kernels) == {"compare": 1}
    counts = count_launches(comps)
    inner = 5 * (1 + 1) + 6 * 1  # 5 trips of (command buffer's fusion + custom call), 6 condition tests
    outer_iter = 2 + inner + 4  # own kernels, the inner loop, the conditional's larger branch
    assert counts["kernels_per_call"] == 2 + 3 * outer_iter + 4 * 1
    assert counts["entry_kernels"] == 2  # the fusion and the async fusion (its -start; the -done only waits)
    loops = {row["body"]: row for row in counts["loops"]}
    assert loops["outer_body"]["trip_count"] == 3 and loops["outer_body"]["per_iter_nested"] == outer_iter
    assert loops["inner_body"]["trip_count"] == 5 and loops["inner_body"]["per_iter"] == 1


def test_kernel_count_finds_a_compiled_scan():
    """On XLA's own output (CPU here): a 7-step scan is found with its trip count and multiplies out."""

    def f(x):
        def body(c, _):
            c = jnp.tanh(c @ c) + 1.0
            return c, c.sum()

        return jax.lax.scan(body, x, None, length=7)

    counts = count_launches(parse_hlo(jax.jit(f).lower(jnp.ones((8, 8))).compile().as_text()))
    (loop,) = counts["loops"]
    assert loop["trip_count"] == 7 and loop["per_iter"] >= 1
    assert counts["kernels_per_call"] >= 7 * loop["per_iter"] + counts["entry_kernels"]


def test_compiler_option_parses_ints_bools_and_strings():
    assert compiler_option("xla_gpu_experimental_force_split_k=1") == ("xla_gpu_experimental_force_split_k", 1)
    assert compiler_option("xla_gpu_triton_gemm_any=True") == ("xla_gpu_triton_gemm_any", True)
    assert compiler_option("xla_gpu_enable_command_buffer=FUSION,CUBLAS") == (
        "xla_gpu_enable_command_buffer", "FUSION,CUBLAS")
    for bad in ("xla_gpu_triton_gemm_any", "=1"):
        with pytest.raises(argparse.ArgumentTypeError, match="KEY=VALUE"):
            compiler_option(bad)


def test_random_discretizer_keeps_actions_inside_their_bounds():
    """The MPC benchmarks' discretizer: every column binned, action bins (what the planner executes) in [-1, 1]."""
    from benchmarks.common import random_discretizer
    from wsts_jax.types import TokenLayout

    layout = TokenLayout(obs_dim=3, act_dim=2, n_bins=16)
    centers = jnp.asarray(random_discretizer(layout, n_rows=2_000).centers)
    assert centers.shape == (layout.transition_dim, layout.n_bins)
    assert bool(jnp.all(jnp.abs(centers[layout.act_slice]) <= 1.0))
    assert float(jnp.max(jnp.abs(centers[: layout.obs_dim]))) > 1.0  # observations are not clipped


def test_campaign_status_reads_both_kinds_of_policy_calls(tmp_path):
    """The campaign's policies stage from committed files: a merged results JSON (usable only beside its policies
    archive) and a run archive's progress log; the best usable return per env and the next call."""
    import io
    import json
    import tarfile

    from benchmarks import campaign

    call1 = tmp_path / "policies_call1"
    call1.mkdir()
    snaps = lambda pairs: {"training": {"snapshots": [{"step": s, "eval_return": r} for s, r in pairs]}}  # noqa: E731
    merged = {"halfcheetah": {"envs": {"halfcheetah": snaps([(100, 3000.0), (200, 9800.0)])}},
              "hopper": {"envs": {"hopper": snaps([(100, 3000.0)])}}}  # hopper's archive is missing: lost
    (call1 / "policies_results.json").write_text(json.dumps(merged))
    (call1 / "halfcheetah_policies.tar.gz").write_bytes(b"")
    call2 = tmp_path / "policies_call2"
    call2.mkdir()
    log = "\n".join(json.dumps({"step": s, "eval/episode_reward": r}) for s, r in [(0, 5.0), (50, 700.0)])
    with tarfile.open(call2 / "hopper_run.tar.gz", "w:gz") as tar:
        info = tarfile.TarInfo("hopper/progress.jsonl")
        info.size = len(log.encode())
        tar.addfile(info, io.BytesIO(log.encode()))
    progress = campaign.policy_progress(str(tmp_path))
    assert progress["halfcheetah"].done and progress["halfcheetah"].best_return == 9800.0
    assert progress["hopper"].best_return == 700.0 and not progress["hopper"].done
    assert progress["hopper"].env_steps == 50 and not progress["walker2d"].calls
    nxt = campaign.next_command(progress)
    assert "ENVS=hopper" in nxt  # 700 / 2587 of the way, ahead of walker2d's nothing
    assert any("walker2d" in line and "no committed run" in line for line in campaign.status_lines(str(tmp_path)))


def test_campaign_packs_a_sac_run_that_the_next_call_unpacks_and_resumes(tmp_path):
    """campaign pack / unpack: a budget-stopped toy SAC run packed (progress, checkpoints, reduced state),
    unpacked elsewhere, resumed to its end; status reads a committed runs/<env>_run.tar.gz; the checkpoints kept
    are those a level may use."""
    from benchmarks import campaign
    from wsts_jax.behavior import sac, train_behavior_policy
    from wsts_jax.envs import make_env

    toy = make_env("toy", max_steps=20)
    kwargs = dict(num_timesteps=200, num_envs=4, batch_size=8, min_replay_size=32, max_replay_size=1024,
                  grad_updates_per_step=1, num_eval_envs=4, learning_rate=1e-3, discounting=0.97)
    net = dict(hidden_layer_sizes=[8, 8], activation="relu")
    go = lambda run_dir: train_behavior_policy("toy", None, "sac", kwargs, num_evals=4, network=net, env=toy,  # noqa: E731
                                               log=lambda *_: None, run_dir=str(run_dir), budget_s=0.0)
    go(tmp_path / "gpu" / "toy")
    archive = tmp_path / "toy_run.tar.gz"
    packed = campaign.pack_run(str(tmp_path / "gpu" / "toy"), str(archive), buffer_keep=40)
    assert packed["state_step"] == 88 and packed["checkpoints"] == [88]
    with pytest.raises(ValueError, match="over the 1000 a returned file may have"):
        campaign.pack_run(str(tmp_path / "gpu" / "toy"), str(tmp_path / "big.tar.gz"), max_bytes=1000)
    run_dir = campaign.unpack_run(str(archive), str(tmp_path / "next"))
    assert sac.read_state(os.path.join(run_dir, "state")).meta["buffer"]["saved"] == 40
    result = go(run_dir)  # the next call: goes on from the reduced state (one epoch more)
    assert [s.step for s in result.snapshots] == [88, 144]
    (tmp_path / "root" / "runs").mkdir(parents=True)
    campaign.pack_run(run_dir, str(tmp_path / "root" / "runs" / "hopper_run.tar.gz"), state=False)
    progress = campaign.policy_progress(str(tmp_path / "root"))
    assert progress["hopper"].env_steps == 144 and progress["hopper"].calls == ["runs/hopper_run.tar.gz"]
    assert "ENVS=hopper" in campaign.next_command(progress, str(tmp_path / "root"))  # its run goes on first

    keep = campaign.checkpoints_to_keep(
        [{"step": 0, "eval/episode_reward": 5.0}, {"step": 10, "eval/episode_reward": 100.0},
         {"step": 20, "eval/episode_reward": 900.0}, {"step": 30, "eval/episode_reward": float("nan")},
         {"step": 40, "eval/episode_reward": 2000.0}, {"step": 50, "eval/episode_reward": 1500.0},
         {"step": 60, "eval/episode_reward": 3000.0}, {"step": 70, "eval/episode_reward": 2500.0}], ceiling=1000.0)
    assert keep == {10, 20, 60, 70, 40}  # <= 1000, and the 3 best (step 0 has no checkpoint, NaN no evaluation)


def test_campaign_checks_dataset_digests_and_annotates_results(tmp_path):
    """campaign digest: a regenerated dataset must match the recorded sha256; campaign annotate: a result JSON
    gains the commit, the model's data digest and steps, and the dataset's recorded sha256."""
    import json

    from benchmarks import campaign
    from wsts_jax.io import file_digest

    data = tmp_path / "hopper-medium.hdf5"
    data.write_bytes(b"rows")
    assert campaign.check_digest("hopper-medium", str(data), root=str(tmp_path)) == (file_digest(str(data)), None)
    (tmp_path / "datasets.json").write_text(json.dumps({"hopper-medium": {"sha256": file_digest(str(data))}}))
    assert campaign.check_digest("hopper-medium", str(data), root=str(tmp_path))[1] == file_digest(str(data))
    data.write_bytes(b"other rows")
    with pytest.raises(ValueError, match="no longer makes the same file"):
        campaign.check_digest("hopper-medium", str(data), root=str(tmp_path))
    model = tmp_path / "model"
    model.mkdir()
    (model / "train.json").write_text(json.dumps({"dataset_digest": "d1", "schedule": {"total_steps": 100}}))
    (model / "model.json").write_text(json.dumps({"metadata": {"steps": 30, "calibration": {"nll_after": 1.5}}}))
    result = tmp_path / "r.json"
    result.write_text(json.dumps({"dataset": "hopper-medium", "seeds": []}))
    campaign.annotate_result(str(result), str(model), "c0ffee", root=str(tmp_path))
    assert json.loads(result.read_text()) == {"dataset": "hopper-medium", "seeds": [], "campaign": {
        "commit": "c0ffee", "dataset_digest": "d1",
        "dataset_sha256": json.loads((tmp_path / "datasets.json").read_text())["hopper-medium"]["sha256"],
        "model_steps": 30, "model_planned_steps": 100, "model_holdout_nll": 1.5}}


def test_campaign_next_walks_the_stages_in_order(tmp_path):
    """With every policy at its target: levels per env, then a TT per dataset (the study's dataset first), then
    EM-BS and WSTS per model, then nothing."""
    import json

    from benchmarks import campaign

    progress = {env: campaign.PolicyProgress(env, best_return=1e6, calls=["x"]) for env in campaign.ENVS}
    root = tmp_path
    assert campaign.next_command(progress, str(root)) == "STAGE=levels ENVS=hopper bash benchmarks/campaign.sh"
    (root / "levels").mkdir()
    for env in campaign.ENVS:
        (root / "levels" / f"{env}_levels_results.json").write_text("{}")
    assert "STAGE=tt NAME=halfcheetah-medium-replay " in campaign.next_command(progress, str(root))
    for name in campaign.dataset_names():
        (root / "models" / name).mkdir(parents=True)
        (root / "models" / name / "model.json").write_text(json.dumps({"metadata": {"steps": 10}}))
        (root / "models" / name / "train.json").write_text(json.dumps({"schedule": {"total_steps": 100}}))
    assert campaign.model_steps("hopper-medium", str(root)) == (10, 100)
    nxt = campaign.next_command(progress, str(root))
    assert "STAGE=plan NAME=halfcheetah-medium-replay PLANNER=embs" in nxt
    (root / "results").mkdir()
    for name in campaign.dataset_names():
        for planner in ("embs", "wsts"):
            (root / "results" / f"{name}_{planner}_x.json").write_text("{}")
    assert "all done" in campaign.next_command(progress, str(root))
    assert any("hopper-medium " in line and "10 of 100 steps" in line for line in campaign.status_lines(str(root)))


def test_bench_suite_names_its_cases_and_their_flags():
    """``benchmarks/bench.sh``'s dry run prints one command per named case, each flag one its module defines;
    an unknown case is refused before anything runs."""
    import os
    import re
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cases = ["planning", "mpc", "training", "physics", "kernels", "profile", "startup", "levers"]
    env = dict(os.environ, DRY="1", CASES=" ".join(cases), OUT="/tmp/b")
    proc = subprocess.run(["bash", "benchmarks/bench.sh"], cwd=root, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert [line.split(" ")[0] for line in lines] == cases
    for case, line in zip(cases, lines, strict=True):
        module = re.search(r"-m benchmarks\.(\w+)", line).group(1)
        with open(os.path.join(root, "benchmarks", f"{module}.py")) as f:
            source = f.read()
        for flag in re.findall(r" (--[a-z-]+)", line):
            assert f'"{flag}"' in source, (case, flag)
        assert line.endswith(f"--out /tmp/b/{case}.json")
    bad = subprocess.run(["bash", "benchmarks/bench.sh"], cwd=root, env=dict(env, CASES="planning nope"),
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown case 'nope'" in bad.stderr


def test_campaign_curves_plot_every_committed_call(tmp_path):
    from benchmarks import campaign

    curves = campaign.policy_curves(usable_only=False)
    assert {env for env, _, curve in curves if curve} == set(campaign.ENVS)  # calls 1-6 are committed
    out = campaign.plot_curves(str(tmp_path / "curves.png"))
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
