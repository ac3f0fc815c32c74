"""The evaluation batch sharded over 8 forced CPU devices gives the same results as one device, and a run cut on 8
devices resumes on one."""

import json
import os
import subprocess
import sys
import textwrap


def run_on_cpu_devices(script: str, n_devices: int, *args: str, timeout: int = 600):
    """Run ``script`` in a fresh interpreter with ``n_devices`` forced CPU devices (the flag must be set before
    jax starts) from the repository root; its last stdout line, parsed as JSON."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n_devices}".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-c", script, *args], env=env, cwd=root, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys
    import jax
    assert jax.device_count() == 8, jax.devices()
    from tests.test_rollout import TINY_PLAN, toy_model
    from wsts_jax.configs import EvalConfig
    from wsts_jax.evaluation.evaluate import evaluate
    model = toy_model()
    cfg = EvalConfig(env="toy", physics=None, n_seeds=3, max_steps=8, chunk_steps=4)
    out = {}
    # another decode attention on every device as on one
    for n, attention in ((1, None), (8, None), (8, "reduce")):
        plan = dataclasses.replace(TINY_PLAN, attention=attention)
        res = evaluate(model, plan, cfg, f"{sys.argv[1]}/r{n}{attention}.json", deltas=[0.5, 2.0],
                       ref_returns=(0.0, 8.0), progress=False, log=lambda *_: None, n_devices=n)
        out[f"{n}{attention}"] = [[s["return"] for s in r["seeds"]] for r in res] + [[r["n_devices"] for r in res]]
    # cut on 8 devices (6 episodes padded to 8), resumed on 1
    kw = dict(deltas=[0.5, 2.0], ref_returns=(0.0, 8.0), progress=False, log=lambda *_: None)
    evaluate(model, TINY_PLAN, cfg, f"{sys.argv[1]}/cut.json", n_devices=8, stop_after_chunks=1, **kw)
    res = evaluate(model, TINY_PLAN, cfg, f"{sys.argv[1]}/cut.json", n_devices=1, **kw)
    out["resumed"] = [[s["return"] for s in r["seeds"]] for r in res] + [[r["n_devices"] for r in res]]
    print(json.dumps(out))
""")


def test_sharded_evaluation_equals_single_device(tmp_path):
    out = run_on_cpu_devices(SCRIPT, 8, str(tmp_path))
    one = out["1None"]
    assert one[-1] == [1, 1] and out["8None"][-1] == out["8reduce"][-1] == [8, 8]
    assert len(one[0]) == 3 and len(one[1]) == 3  # 2 deltas x 3 seeds = 6 episodes, padded to 8 and dropped
    assert out["resumed"][-1] == [1, 1]
    for eight in (out["8None"], out["8reduce"], out["resumed"]):
        for a, b in zip(one[:-1], eight[:-1], strict=True):
            assert all(abs(x - y) <= 1e-4 * max(1.0, abs(x)) for x, y in zip(a, b, strict=True)), (a, b)


MAP_SCRIPT = textwrap.dedent("""
    import json
    import jax, jax.numpy as jnp
    from wsts_jax.sharding import batch_mesh, map_over_batch, replicate, shard_batch
    mesh = batch_mesh(4)
    seen = []
    def fn(shared, batched):  # records the batch it was traced for
        seen.append(batched["x"].shape[0])
        return {"x": batched["x"] * shared + jnp.arange(batched["x"].shape[0])}
    x = jnp.arange(8.0)
    y = jax.jit(map_over_batch(fn, mesh))(replicate(jnp.float32(2.0), mesh), shard_batch({"x": x}, mesh))
    print(json.dumps({"seen": seen, "y": [float(v) for v in y["x"]],
                      "sharding": str(y["x"].sharding.spec), "hlo_collectives": any(
                          op in jax.jit(map_over_batch(fn, mesh)).lower(jnp.float32(2.0), {"x": x}).compile()
                          .as_text() for op in ("all-gather", "all-reduce", "all-to-all"))}))
""")


def test_map_over_batch_runs_each_devices_slice_alone():
    """Every device traces ``fn`` for its own 2 of the 8 rows (so a per-row arange restarts on each), the result
    stays split over the batch axis, and the compiled program has no collective."""
    out = run_on_cpu_devices(MAP_SCRIPT, 4, timeout=300)
    assert set(out["seen"]) == {2}
    assert out["y"] == [2.0 * i + i % 2 for i in range(8)]
    assert "batch" in out["sharding"]
    assert not out["hlo_collectives"]


TRAIN_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    assert jax.device_count() == 8
    from tests.test_training import TINY_DATA, TINY_MODEL, learnable_dataset
    from wsts_jax.configs import TrainConfig
    from wsts_jax.training.loop import train
    cfg = TrainConfig(batch_size=32, learning_rate=3e-3, n_epochs=5, steps_per_call=10, checkpoint_every=100,
                      max_steps=20)
    losses = {}
    for n in (1, 8):
        out = f"{sys.argv[1]}/run{n}"
        train(learnable_dataset(), out, TINY_DATA, TINY_MODEL, cfg, progress=False, log=lambda *_: None, n_devices=n)
        losses[n] = [json.loads(line)["train/loss"] for line in open(out + "/metrics.jsonl")]
    print(json.dumps(losses))
""")


def test_data_parallel_training_matches_one_device(tmp_path):
    losses = run_on_cpu_devices(TRAIN_SCRIPT, 8, str(tmp_path))
    one, eight = losses["1"], losses["8"]
    assert len(one) == len(eight) == 2
    # same batches and dropout keys; only the reduction order of the gradient all-reduce differs
    assert all(abs(a - b) < 1e-3 * abs(a) for a, b in zip(one, eight, strict=True)), (one, eight)
