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
    nxt = campaign.next_command(progress, str(tmp_path))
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
    # a dataset made in this call (not in datasets.json yet): the sha256 from the tt stage's digest line
    record = tmp_path / "hopper-medium-replay_dataset.json"
    record.write_text(json.dumps({"name": "hopper-medium-replay", "sha256": "ab" * 32}))
    result.write_text(json.dumps({"dataset": "hopper-medium-replay", "seeds": []}))
    added = campaign.annotate_result(str(result), str(model), "c0ffee", root=str(tmp_path), dataset_record=str(record))
    assert added["dataset_sha256"] == "ab" * 32
    result.write_text(json.dumps({"dataset": "walker2d-medium", "seeds": []}))  # another dataset's line: no sha256
    assert campaign.annotate_result(str(result), str(model), "c0ffee", root=str(tmp_path),
                                    dataset_record=str(record))["dataset_sha256"] is None
    # a model trained on other rows of the same name (the study's first run): the recorded file is not its data
    def sha_with(rows_digest):
        (tmp_path / "datasets.json").write_text(json.dumps(
            {"hopper-medium": {"sha256": "cd" * 32, "content_digest": rows_digest}}))
        result.write_text(json.dumps({"dataset": "hopper-medium", "seeds": []}))
        return campaign.annotate_result(str(result), str(model), "c0ffee", root=str(tmp_path))["dataset_sha256"]

    assert sha_with("d2") is None and sha_with("d1") == "cd" * 32


def _campaign_model(root, name, steps, planned=1000, chunk=100, early=None, nll=2.0):
    """A committed model's model.json and train.json, as ``wsts-jax train`` writes the fields the campaign reads."""
    import json

    folder = root / "models" / name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "model.json").write_text(json.dumps(
        {"metadata": {"steps": steps, "stopped_early": early, "calibration": {"nll_after": nll}}}))
    (folder / "train.json").write_text(json.dumps(
        {"schedule": {"total_steps": planned}, "train": {"steps_per_call": chunk}, "dataset_digest": "data"}))
    return folder


def _campaign_result(root, name, planner, tag, steps=None, nll=None, scores=(40.0, 42.0)):
    import json

    from benchmarks import campaign

    folder = root / "results"
    if tag in ("train10", "train30"):  # the study's earlier milestones: beside the campaign's folder
        folder = type(root)(campaign.study_dir(str(root)))
    folder.mkdir(exist_ok=True)
    (folder / f"{name}_{planner}_{tag}.json").write_text(json.dumps(
        {"seeds": [{"score": x} for x in scores],
         "campaign": {"model_steps": steps, "model_holdout_nll": nll, "dataset_digest": "data"}}))


def test_campaign_next_walks_the_stages_in_order(tmp_path):
    """The study's dataset goes first once its env has levels: TT to 10%, EM-BS on it then on to 30% (the
    committed model planned before a later export replaces it), the bf16 twin, 30%, 100%; a time budget's model
    is trained on, a milestone trained past is skipped. Then the levels left, a TT per dataset (bf16 when the twin
    allows it), the planners per model, and nothing."""
    import json

    from benchmarks import campaign

    progress = {env: campaign.PolicyProgress(env, best_return=1e6, calls=["x"]) for env in campaign.ENVS}
    root, c, sh = tmp_path, campaign.CURVE_DATASET, "bash benchmarks/campaign.sh"
    nxt = lambda: campaign.next_command(progress, str(root))  # noqa: E731
    plan = f"COMMIT=$(git rev-parse HEAD) NAME={c} PLANNER=embs"
    both = f'COMMIT=$(git rev-parse HEAD) NAME={c} PLANNER="embs wsts"'
    assert nxt() == f"STAGE=levels ENVS=hopper {sh}"
    (root / "levels").mkdir()
    (root / "levels" / "halfcheetah_levels_results.json").write_text("{}")
    assert nxt() == f"STAGE=tt NAME={c} EXPORT_AT=10% {sh}"  # before the other envs' levels: evidence first
    budget = {"step": 80, "planned_steps": 1000, "time_budget_s": 420}
    _campaign_model(root, c, 80, early=budget)
    assert nxt() == f"STAGE=tt NAME={c} EXPORT_AT=10% {sh}"  # cut short by the time budget: on to 10%
    _campaign_model(root, c, 100, early={"step": 100, "planned_steps": 1000, "export_at": 100})
    assert nxt() == f'{both} TAG=train10 STAGE="plan tt" EXPORT_AT=30% {sh}'
    _campaign_result(root, c, "embs", "train10", steps=100, nll=2.0)
    _campaign_result(root, c, "wsts", "train10", steps=100, nll=2.0, scores=(30.0, 31.0))
    assert "  the same models, WSTS at the paper's delta: 10% 30.5, 30% -, 100% -" in campaign.status_lines(str(root))
    twin = f'STAGE=tt NAME={c} VARIANT=-bf16 TT_FLAGS="--model-dtype bfloat16" EXPORT_AT=10% {sh}'
    assert nxt() == twin
    assert any(line.endswith("bf16 training: not measured yet") for line in campaign.status_lines(str(root)))
    _campaign_model(root, c + "-bf16", 100, early={"export_at": 100}, nll=2.03)
    assert campaign.bf16_verdict(str(root)) == (2.0, 2.03, False)  # 1.5% worse
    assert nxt() == f"STAGE=tt NAME={c} EXPORT_AT=30% {sh}"
    _campaign_model(root, c, 300, early={"export_at": 300})
    assert nxt() == f'{both} TAG=train30 STAGE="plan tt" {sh}'
    _campaign_result(root, c, "embs", "train30", steps=300)
    _campaign_model(root, c, 700, early=budget)
    assert nxt() == f"STAGE=tt NAME={c} {sh}"
    _campaign_model(root, c, 1000)
    assert nxt() == f"{plan} TAG=train100 STAGE=plan {sh}"
    _campaign_result(root, c, "embs", "train100", steps=1000)
    assert nxt() == f"STAGE=levels ENVS=hopper {sh}"  # the study done: the stages as before
    for env in campaign.ENVS:
        (root / "levels" / f"{env}_levels_results.json").write_text("{}")
    tt = f'COMMIT=$(git rev-parse HEAD) STAGE="tt plan" NAME=hopper-medium-replay{{}} PLANNER=embs TAG=paper {sh}'
    assert nxt() == tt.format("")
    _campaign_model(root, c + "-bf16", 100, early={"export_at": 100}, nll=2.01)
    assert nxt() == tt.format(' TT_FLAGS="--model-dtype bfloat16"')
    for name in campaign.dataset_names():
        _campaign_model(root, name, 1000)
    assert campaign.model_steps("hopper-medium", str(root)) == (1000, 1000)
    assert f"STAGE=plan NAME={c} PLANNER=wsts" in nxt()  # the study's train100 is its EM-BS result
    for name in campaign.dataset_names():
        for planner in ("embs", "wsts"):
            _campaign_result(root, name, planner, "x")
    assert "all done" in nxt()
    lines = campaign.status_lines(str(root))
    assert f"  the training-length study ({c}, EM-BS): 10% 41.0 (step 100), 30% 41.0 (step 300), 100% 41.0 " \
           "(step 1000)" in lines
    assert "  bf16 training: held-out NLL 2.0100 vs float32's 2.0000: allowed (within 1%)" in lines
    points = campaign.study_points(str(root))
    assert [(p["tag"], p["steps"], p["score"], p["seeds"]) for p in points] == [
        ("train10", 100, 41.0, 2), ("train30", 300, 41.0, 2), ("train100", 1000, 41.0, 2)]
    sweep = {"delta": 1.0, "seeds": [{"score": 50.0}], "campaign": {"model_steps": 1000}}
    (root / "results" / f"{c}_wsts_sweep.delta-1.json").write_text(json.dumps(sweep))  # the paper's delta
    (root / "results" / f"{c}_wsts_sweep.delta-5.json").write_text(json.dumps({**sweep, "delta": 5.0}))
    assert [(p["tag"], p["score"]) for p in campaign.study_points(str(root), "wsts")] == [
        ("train10", 30.5), ("train100", 50.0)]
    assert campaign.plot_study(str(tmp_path / "study.png"), str(root)) == str(tmp_path / "study.png")
    assert (tmp_path / "study.png").stat().st_size > 0
    assert campaign.plot_study(str(tmp_path / "none.png"), str(tmp_path / "empty")) is None

    # a milestone trained past before it was planned is left out of the study
    other = tmp_path / "other"
    (other / "levels").mkdir(parents=True)
    (other / "levels" / "halfcheetah_levels_results.json").write_text("{}")
    _campaign_result(other, c, "embs", "train10", steps=100, nll=2.0)
    _campaign_model(other, c + "-bf16", 100, early={"export_at": 100})
    _campaign_model(other, c, 700, early=budget)
    assert campaign.next_command(progress, str(other)) == f"STAGE=tt NAME={c} {sh}"


def test_campaign_reached_tells_a_milestone_from_a_time_budget(tmp_path):
    from benchmarks import campaign

    end = _campaign_model(tmp_path, "a", 1000)
    milestone = _campaign_model(tmp_path, "b", 100, early={"export_at": 100, "planned_steps": 1000})
    cut = _campaign_model(tmp_path, "c", 80, early={"time_budget_s": 420, "planned_steps": 1000})
    assert campaign.reached(str(end)) == (True, f"{end}: the schedule's end, step 1000")
    assert campaign.reached(str(milestone)) == (True, f"{milestone}: the milestone at step 100 of 1000")
    ok, line = campaign.reached(str(cut))
    assert not ok and "the time budget stopped it at step 80 of 1000" in line
    ok, line = campaign.reached(str(tmp_path / "none"))
    assert not ok and "no exported model" in line
    with pytest.raises(SystemExit) as exit_info:
        campaign.main(["reached", str(cut)])
    assert exit_info.value.code == 1


def test_campaign_land_puts_each_returned_file_in_its_place(tmp_path):
    """``campaign land DIR``: runs, levels, the shipped policy tree (replaced), a model with its training state
    (dropped at the schedule's end), a dataset's digest (a different one is an error), results; other files
    stay where they are."""
    import io
    import json
    import tarfile

    from benchmarks import campaign

    def tar_of(path, files):
        with tarfile.open(path, "w:gz") as tar:
            for name, text in files.items():
                info = tarfile.TarInfo(name)
                info.size = len(text.encode())
                tar.addfile(info, io.BytesIO(text.encode()))

    call, root, assets = tmp_path / "call", tmp_path / "root", tmp_path / "assets"
    call.mkdir()
    (assets / "walker2d" / "old").mkdir(parents=True)
    (call / "hopper_run.tar.gz").write_bytes(b"run")
    (call / "walker2d_levels_results.json").write_text("{}")
    tar_of(call / "walker2d_policies.tar.gz", {"walker2d/expert/policy.json": "{}", "snapshots/walker2d/x": "x"})
    model = {"metadata": {"steps": 100, "stopped_early": {"export_at": 100}}}
    train = {"schedule": {"total_steps": 1000}, "train": {"steps_per_call": 100}}
    tar_of(call / "hopper-medium_model.tar.gz", {"./model.json": json.dumps(model), "./train.json": json.dumps(train)})
    (call / "hopper-medium_state.tgz.part-aa").write_bytes(b"a")
    (call / "hopper-medium_state.tgz.part-ab").write_bytes(b"b")
    (call / "hopper-medium_dataset.json").write_text(json.dumps({"name": "hopper-medium", "sha256": "ab" * 32}))
    (call / "hopper-medium_embs_paper.json").write_text("{}")
    (call / f"{campaign.CURVE_DATASET}_embs_train10.json").write_text("{}")
    (call / f"{campaign.CURVE_DATASET}_wsts_train30.json").write_text("{}")
    (call / f"{campaign.CURVE_DATASET}_wsts_train30-lowdelta.delta-0.001.json").write_text("{}")
    (call / "walker2d-medium-replay_embs_early18k.json").write_text("{}")  # a first look: not Table 1's
    (call / "notes.txt").write_text("")
    lines = campaign.land(str(call), str(root), str(assets))
    assert (root / "runs" / "hopper_run.tar.gz").read_bytes() == b"run"
    assert (root / "levels" / "walker2d_levels_results.json").exists()
    assert sorted(p.name for p in (assets / "walker2d").iterdir()) == ["expert"]  # replaced, snapshots left out
    folder = root / "models" / "hopper-medium"
    assert sorted(p.name for p in folder.iterdir()) == ["model.json", "train.json", "train_state.tgz.part-aa",
                                                        "train_state.tgz.part-ab"]
    datasets = json.loads((root / "datasets.json").read_text())
    assert datasets == {"hopper-medium": {"sha256": "ab" * 32, "command": "wsts-jax generate --env hopper "
                                                                          "--dataset medium --out hopper-medium.hdf5"}}
    assert (root / "results" / "hopper-medium_embs_paper.json").exists()
    assert (tmp_path / "root_study" / f"{campaign.CURVE_DATASET}_embs_train10.json").exists()
    assert (tmp_path / "root_study" / f"{campaign.CURVE_DATASET}_wsts_train30.json").exists()
    assert (tmp_path / "root_study" / f"{campaign.CURVE_DATASET}_wsts_train30-lowdelta.delta-0.001.json").exists()
    assert (tmp_path / "root_study" / "walker2d-medium-replay_embs_early18k.json").exists()
    assert not (root / "results" / "walker2d-medium-replay_embs_early18k.json").exists()
    assert "notes.txt: not a campaign file, left where it is" in lines
    # the next call ends the schedule: the model replaced, the old state parts dropped and none kept
    model["metadata"] = {"steps": 1000, "stopped_early": None}
    tar_of(call / "hopper-medium_model.tar.gz", {"./model.json": json.dumps(model), "./train.json": json.dumps(train)})
    (call / "hopper-medium_state.tgz.part-ab").unlink()
    campaign.land(str(call), str(root), str(assets))
    assert sorted(p.name for p in folder.iterdir()) == ["model.json", "train.json"]
    (call / "hopper-medium_dataset.json").write_text(json.dumps({"name": "hopper-medium", "sha256": "cd" * 32}))
    with pytest.raises(ValueError, match="records abab"):
        campaign.land(str(call), str(root), str(assets))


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


def test_diagnose_wsts_reads_the_portfolio_of_the_final_candidates(tmp_path):
    """diagnose_wsts on a toy model: at delta 0 WSTS's weights are the argmax (about one effective candidate), at
    a huge delta they spread over all; EM-BS keeps its B distinct beams; the JSON and the figure are written."""
    import dataclasses
    import json

    import jax.numpy as jnp
    import numpy as np

    from benchmarks import diagnose_wsts
    from tests.test_rollout import TINY_PLAN, toy_model
    from wsts_jax.configs import PlannerConfig
    from wsts_jax.data.dataset import OfflineDataset
    from wsts_jax.errors import InputError

    model = toy_model()
    rng = np.random.default_rng(0)
    n, episode = 60, 20
    ends = (np.arange(n) % episode) == episode - 1
    data = OfflineDataset.from_arrays(rng.normal(size=(n, 2)), rng.uniform(-1, 1, size=(n, 1)), rng.normal(size=n),
                                      np.zeros(n, bool), ends)
    embs = PlannerConfig(method="embs", horizon=2, beam_width=2, n_expand=2)
    record = diagnose_wsts.diagnose(model, data, embs, TINY_PLAN, n_contexts=6, deltas=[0.0, 1e6])
    assert record["candidates"] == 4 and record["embs"]["n_distinct"] == [2.0, 2.0]
    greedy, spread = record["wsts"]
    # delta 0: the argmax (ties split evenly: the toy's coarse bins tie some candidates); a huge delta: close to the
    # minimum-variance portfolio, here near uniform over the 4
    assert greedy["effective_candidates"][0] < 1.5 and greedy["max_weight"][0] > 0.75
    assert greedy["expected_distinct"][0] < 1.25
    assert spread["effective_candidates"][0] > 3.5 and spread["expected_distinct"][0] > 1.6
    # the selection's pressure: the argmax drops the others and leaves nothing below the median; a huge delta
    # drops none and leaves some weight there
    assert greedy["zero_weight"][0] >= 2 and greedy["weight_below_median"][0] < 0.05
    assert spread["zero_weight"][0] == 0 and spread["weight_below_median"][0] > 0.05
    np.testing.assert_allclose(greedy["predicted_return_gap"][0],
                               greedy["predicted_return"][0] - record["embs"]["predicted_return"][0], atol=1e-4)
    assert 0.0 <= spread["same_action"] <= 1.0 and 0.0 <= record["embs"]["same_action_other_keys"] <= 1.0
    assert record["mu_spread_over_sigma"][0] > 0
    value = record["value_token"]
    assert value["positions"] == 6 * 4 and 0.0 <= value["stop_mass"] <= 1.0 and value["within_sigma"] > 0
    with pytest.raises(SystemExit, match="--contexts 1"):
        diagnose_wsts.main(["--model", "x", "--dataset", "y", "--preset", "z", "--contexts", "1", "--out", "o"])
    tree = diagnose_wsts.diagnose(model, data, embs, dataclasses.replace(TINY_PLAN, covariance="tree"),
                                  n_contexts=3, deltas=[0.0, 1e6])
    assert tree["wsts_config"]["covariance"] == "tree"
    assert tree["wsts"][0]["effective_candidates"][0] < 1.5 < tree["wsts"][1]["effective_candidates"][0]
    # windows before a termination: none without one; else their current step is among an ending's last D steps
    with pytest.raises(InputError, match="ends in a termination"):
        diagnose_wsts.contexts_from(data, model.layout, model.discretizer, 4, 2, before_terminal=3)
    terminals = np.zeros(n, bool)
    terminals[39] = True  # the second episode (rows 20-39) ends in a fall
    fell = OfflineDataset.from_arrays(data.observations, data.actions, data.rewards, terminals, ends)
    tokens, lengths = diagnose_wsts.contexts_from(fell, model.layout, model.discretizer, 8, 2, before_terminal=3)
    obs_dim = model.layout.obs_dim
    expected = {tuple(np.asarray(model.discretizer.encode(jnp.asarray(fell.observations[t]))).tolist())
                for t in (37, 38, 39)}
    for row, length in zip(np.asarray(tokens), np.asarray(lengths), strict=True):
        assert tuple(row[length - obs_dim:length].tolist()) in expected
    png = diagnose_wsts.plot({**tree, "preset": "toy", "before_terminal": 3}, str(tmp_path / "d.png"))
    assert (tmp_path / "d.png").stat().st_size > 0 and png.endswith("d.png")
    json.dumps(record)  # plain JSON


def test_campaign_study_first_run_first_looks_and_bf16_on_other_data(tmp_path):
    """The study's first run (``-run1`` tags, in the study's folder) is read apart from the current one and drawn
    beside it; a first-look result (``early*``) gets a status line and no Table-1 count; the bf16 twin trained
    on other data than float32's gives no verdict."""
    import json

    from benchmarks import campaign

    root, c = tmp_path / "root", campaign.CURVE_DATASET
    root.mkdir()
    study = type(root)(campaign.study_dir(str(root)))
    study.mkdir()
    for planner, scores in (("embs", (34.0, 36.0)), ("wsts", (30.0, 32.0))):
        (study / f"{c}_{planner}_train10{campaign.STUDY_RUN1}.json").write_text(json.dumps(
            {"seeds": [{"score": x} for x in scores], "campaign": {"model_steps": 100, "model_holdout_nll": 2.5}}))
    assert campaign.study_points(str(root)) == []
    assert [(p["tag"], p["score"]) for p in campaign.study_points(str(root), "wsts", campaign.STUDY_RUN1)] == [
        ("train10", 31.0)]
    assert campaign.plot_study(str(tmp_path / "s.png"), str(root)) == str(tmp_path / "s.png")
    (study / "walker2d-medium-replay_embs_early18k.json").write_text(json.dumps(
        {"seeds": [{"score": 80.0}, {"score": 90.0}], "campaign": {"model_steps": 18600,
                                                                     "model_planned_steps": 296900}}))
    lines = campaign.status_lines(str(root))
    assert "  its first run (a dataset file not remakeable; EM-BS / WSTS): 10% 35.0 / 31.0, 30% - / -" in lines
    assert "  first look, walker2d-medium-replay at 18600 of 296900 steps: embs 85.0 ± 5.0 (2 seeds)" in lines
    assert campaign.result_files("walker2d-medium-replay", "embs", str(root)) == []
    (study / f"{c}_embs_train10.json").write_text(json.dumps(
        {"seeds": [{"score": 1.0}], "campaign": {"model_holdout_nll": 2.0, "dataset_digest": "aaaa"}}))
    twin = _campaign_model(root, c + "-bf16", 100, early={"export_at": 100}, nll=2.0)
    train = json.loads((twin / "train.json").read_text())
    (twin / "train.json").write_text(json.dumps({**train, "dataset_digest": "bbbb"}))
    assert campaign.bf16_verdict(str(root)) is None  # other data: not comparable
    lines = campaign.status_lines(str(root))
    assert any(line.startswith("  bf16 twin: trained, but not on the data") for line in lines)
    (twin / "train.json").write_text(json.dumps({**train, "dataset_digest": "aaaa"}))
    assert campaign.bf16_verdict(str(root)) == (2.0, 2.0, True)


def test_campaign_land_keeps_an_unfinished_plan_state_until_its_result(tmp_path):
    """A plan a time budget stopped returns its state in parts (landed in plan_state/, replacing the run's older
    parts; status lists it) and an unfinished result JSON, which stays out; its complete result drops the state."""
    import json

    from benchmarks import campaign

    root, call = tmp_path / "root", tmp_path / "call"
    root.mkdir()
    call.mkdir()
    run = "walker2d-medium-replay_wsts_sweep"
    state = root / campaign.PLAN_STATE
    state.mkdir()
    (state / f"{run}{campaign.PLAN_STATE_PART}ac").write_bytes(b"older")  # a longer, older state
    (call / f"{run}{campaign.PLAN_STATE_PART}aa").write_bytes(b"a")
    (call / f"{run}{campaign.PLAN_STATE_PART}ab").write_bytes(b"b")
    (call / f"{run}.delta-2.json").write_text(json.dumps({"complete": False, "seeds": []}))
    campaign.main(["plan-record", str(call / f"{run}{campaign.PLAN_RECORD}"), f"--run={run}", "--planner=wsts",
                   "--tag=sweep", "--deltas=1,2", "--eval-flags=--plan-risk semivariance", "--model=",
                   "--preset=walker2d-medium-replay"])
    lines = campaign.land(str(call), str(root), str(tmp_path / "assets"))
    assert sorted(p.name for p in state.iterdir()) == sorted([f"{run}{campaign.PLAN_STATE_PART}aa",
                                                              f"{run}{campaign.PLAN_STATE_PART}ab",
                                                              f"{run}{campaign.PLAN_RECORD}"])
    progress = {env: campaign.PolicyProgress(env, best_return=0.0) for env in campaign.ENVS}
    assert campaign.next_command(progress, str(root)) == (  # before anything else: the unfinished plan
        "COMMIT=$(git rev-parse HEAD) STAGE=plan NAME=walker2d-medium-replay PLANNER=wsts TAG=sweep DELTAS=1,2 "
        'EVAL_FLAGS="--plan-risk semivariance" bash benchmarks/campaign.sh')
    assert not campaign.run_finished(run, str(root))
    assert f"{run}.delta-2.json: an unfinished result, left where it is (its plan state goes on)" in lines
    assert not (root / "results").exists()
    assert campaign.plan_in_progress(str(root)) == [run]
    assert any(line.endswith(f"the same command goes on): {run}") for line in campaign.status_lines(str(root)))
    for p in call.iterdir():
        p.unlink()
    (call / f"{run}.delta-2.json").write_text(json.dumps({"complete": True, "seeds": []}))
    assert f"{run}: finished, its plan state dropped" in campaign.land(str(call), str(root), str(tmp_path / "a"))
    assert list(state.iterdir()) == [] and campaign.plan_in_progress(str(root)) == []
    assert (root / "results" / f"{run}.delta-2.json").exists()
    assert campaign.run_finished(run, str(root)) and not campaign.run_finished(run + "x", str(root))


def test_variants_table_classifies_results_by_their_own_settings(tmp_path, monkeypatch):
    """Issue 34's table reads every result of the campaign, its study and its variants' runs, classifies each by
    its planner, delta and planner_config (another delta, an unfinished run or unknown settings: no cell), groups
    them by model, and names the next missing variant's command; land puts ``var-*`` runs in their folder."""
    import json

    from benchmarks import campaign, variants

    root = tmp_path / "campaign"
    study, var = type(root)(campaign.study_dir(str(root))), type(root)(campaign.variants_dir(str(root)))
    for folder in (root / "results", study, var):
        folder.mkdir(parents=True)

    def result(folder, name, planner, delta=None, digest="m1", complete=True, scores=(30.0, 32.0), **cfg):
        record = {"dataset": "walker2d-medium-replay", "planner": planner, "delta": delta, "complete": complete,
                  "model_digest": digest, "device": "H100",
                  "planner_config": {"covariance": "diagonal", "risk": "variance", "execute": "mean", **cfg},
                  "seeds": [{"score": s, "plan/mean_distinct_beams": 20.0} for s in scores],
                  "campaign": {"model_steps": 100, "model_planned_steps": 1000}}
        (folder / name).write_text(json.dumps(record))

    result(study, "walker2d-medium-replay_embs_early.json", "embs")
    result(study, "walker2d-medium-replay_wsts_early.delta-2.json", "wsts", 2.0)  # the paper's delta
    result(study, "walker2d-medium-replay_wsts_early.delta-5.json", "wsts", 5.0, scores=(0.0, 0.0))
    result(var, "walker2d-medium-replay_wsts_var-tree.json", "wsts", 2.0, covariance="tree")
    result(var, "walker2d-medium-replay_wsts_var-weight.json", "wsts", 2.0, complete=False, execute="weight")
    result(var, "walker2d-medium-replay_wsts_var-qp.json", "wsts", 2.0, covariance="qp")
    result(var, "walker2d-medium-replay_wsts_var-wide.json", "wsts", 2.0, covariance="tree", beam_width=64)
    result(var, "walker2d-medium-replay_embs_var-embs.json", "embs", digest="m2", scores=(50.0, 50.0))
    rows = variants.rows(str(root))
    assert [(r.model_digest, sorted(r.cells)) for r in rows] == [("m1", ["embs", "wsts", "wsts-tree"]),
                                                                 ("m2", ["embs"])]
    assert rows[0].cells["wsts"].mean == 31.0 and rows[0].cells["wsts"].distinct_beams == 20.0
    table = variants.table(str(root)).splitlines()
    assert table[2] == ("| walker2d-medium-replay (100 of 1,000; m1) | 31.0 ± 1.0 (20.0 beams) "
                        "| 31.0 ± 1.0 (20.0 beams) | 31.0 ± 1.0 (20.0 beams) | – | – |")

    model = root / "models" / "walker2d-medium-replay"
    model.mkdir(parents=True)
    (model / "model.json").write_text("{}")
    first_run = study / "models" / "walker2d-medium-replay-run1"  # a model with fewer variants measured: not it
    first_run.mkdir(parents=True)
    (first_run / "model.json").write_text("{}")
    monkeypatch.setattr("wsts_jax.model.checkpoint.load_model", lambda path: path)
    monkeypatch.setattr("wsts_jax.evaluation.evaluate.model_digest", lambda path: "m2" if "run1" in path else "m1")
    assert variants.variant_model("walker2d-medium-replay", str(root)) == (str(model), "m1")
    nxt = variants.next_command(str(root))
    assert f"NAME=walker2d-medium-replay MODEL={os.path.relpath(model, variants.REPO)} " in nxt
    assert "TAG=var-semivariance" in nxt
    assert nxt.endswith('EVAL_FLAGS="--plan-risk semivariance" bash benchmarks/campaign.sh')

    call = tmp_path / "call"
    call.mkdir()
    (call / "walker2d-medium-replay_wsts_var-semivariance.json").write_text(json.dumps({"complete": True}))
    campaign.land(str(call), str(root), str(tmp_path / "assets"))
    assert (var / "walker2d-medium-replay_wsts_var-semivariance.json").exists()
    assert not (root / "results" / "walker2d-medium-replay_wsts_var-semivariance.json").exists()


def test_delta_study_tabulates_one_model_and_refuses_mixed_results(tmp_path):
    """delta_study: EM-BS first, WSTS by delta, whole episodes counted against max_steps; results of two models,
    two files in one cell or no WSTS are named errors; the figure is written."""
    import json

    from benchmarks import delta_study
    from wsts_jax.errors import InputError

    def result(planner, delta, scores, lengths, digest="m1"):
        seeds = [{"seed": i, "return": s, "score": s, "length": n, "plan/mean_distinct_beams": 30.0 - i}
                 for i, (s, n) in enumerate(zip(scores, lengths, strict=True))]
        r = {"dataset": "walker2d-medium-replay", "env": "walker2d", "planner": planner, "delta": delta,
             "device": "cpu", "model_digest": digest, "eval_config": {"max_steps": 100}, "seeds": seeds,
             "planner_config": {"method": planner, "execute": "mean"}}
        path = tmp_path / f"{planner}_{delta}_{digest}.json"
        path.write_text(json.dumps(r))
        return str(path)

    embs = result("embs", None, [90.0, 80.0], [100, 100])
    low = result("wsts", 0.5, [70.0, 60.0], [100, 40])
    high = result("wsts", 2.0, [10.0, 30.0], [20, 60])
    rows = delta_study.study_rows(delta_study.load_results([high, embs, low]))
    assert [(r.planner, r.delta, r.full) for r in rows] == [("embs", None, 2), ("wsts", 0.5, 1), ("wsts", 2.0, 0)]
    assert rows[1].mean_se == (65.0, 5.0) and rows[1].beams == 29.5 and rows[1].predicted is None
    text = delta_study.table(rows)
    assert "| WSTS | 2 | 20.0 ± 10.0 | 0 of 2 | 20 / 40 | 29.5 | – |" in text
    with pytest.raises(InputError, match="2 different model_digests"):
        delta_study.study_rows(delta_study.load_results([embs, result("wsts", 1.0, [1.0], [5], digest="m2")]))
    twin = tmp_path / "twin.json"
    twin.write_text(open(low).read())
    with pytest.raises(InputError, match="both wsts at delta 0.5"):
        delta_study.study_rows(delta_study.load_results([low, str(twin)]))
    with pytest.raises(InputError, match="no WSTS result"):
        delta_study.study_rows(delta_study.load_results([embs]))
    # unfinished runs, other variants and a WSTS result without a delta are refused, each file named
    for name, change, why in (("unfinished", {"complete": False, "steps_done": 50}, "unfinished .50 steps"),
                              ("variant", {"planner_config": {"risk": "semivariance", "execute": "mean"}},
                               "a WSTS variant"),
                              ("nodelta", {"delta": None}, "WSTS without a delta")):
        (tmp_path / f"{name}.json").write_text(json.dumps(json.loads(open(high).read()) | change))
        with pytest.raises(InputError, match=f"{name}.json: {why}"):
            delta_study.study_rows(delta_study.load_results([embs, low, str(tmp_path / f"{name}.json")]))
        (tmp_path / f"{name}.json").unlink()
    assert "| 65.0 (1 seed) |" not in text and "(1 seed)" in delta_study.table(
        delta_study.study_rows(delta_study.load_results([result("wsts", 3.0, [1.0], [5], digest="m1")])))
    (tmp_path / "wsts_3.0_m1.json").unlink()
    png = delta_study.plot(rows, str(tmp_path / "d.png"), "title", paper_delta=2.0)
    assert (tmp_path / "d.png").stat().st_size > 0 and png.endswith("d.png")
    with pytest.raises(SystemExit, match="no WSTS result"):
        delta_study.main([embs])
    # grouping by model: a second model with one delta, a variant and an unfinished run are left out
    other = result("wsts", 1.0, [5.0], [5], digest="m2")
    tree = json.loads(open(high).read()) | {"delta": 1.0, "planner_config": {"covariance": "tree", "execute": "mean"}}
    (tmp_path / "tree.json").write_text(json.dumps(tree))
    part = json.loads(open(high).read()) | {"delta": 3.0, "complete": False}
    (tmp_path / "part.json").write_text(json.dumps(part))
    results = delta_study.load_results([embs, low, high, other, str(tmp_path / "tree.json"),
                                        str(tmp_path / "part.json")])
    notes = []
    groups = delta_study.group_by_model(results + delta_study.load_results([str(twin)]), note=notes.append)
    assert list(groups) == [("walker2d-medium-replay", "m1")]
    assert len(notes) == 1 and "wsts_0.5_m1.json left out" in notes[0] and "twin.json is the same" in notes[0]
    assert sorted((r["planner"], r["delta"]) for r in groups[("walker2d-medium-replay", "m1")]) == [
        ("embs", None), ("wsts", 0.5), ("wsts", 2.0)]
    out = tmp_path / "figs"
    for name in ("twin.json", "tree.json", "part.json"):
        (tmp_path / name).unlink()
    delta_study.main([str(tmp_path), "--out-dir", str(out)])
    assert os.listdir(out) == [delta_study.figure_name("walker2d-medium-replay", "m1")]
