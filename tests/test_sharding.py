"""The evaluation batch sharded over 8 forced CPU devices gives the same results as one device."""

import json
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    assert jax.device_count() == 8, jax.devices()
    from tests.test_rollout import TINY_PLAN, toy_model
    from wsts_jax.configs import EvalConfig
    from wsts_jax.evaluation.evaluate import evaluate
    model = toy_model()
    cfg = EvalConfig(env="toy", physics=None, n_seeds=3, max_steps=8, chunk_steps=4)
    out = {}
    for n in (1, 8):
        res = evaluate(model, TINY_PLAN, cfg, f"{sys.argv[1]}/r{n}.json", deltas=[0.5, 2.0], ref_returns=(0.0, 8.0),
                       progress=False, log=lambda *_: None, n_devices=n)
        out[n] = [[s["return"] for s in r["seeds"]] for r in res] + [[r["n_devices"] for r in res]]
    print(json.dumps(out))
""")


def test_sharded_evaluation_equals_single_device(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], env=env, cwd=root, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    one, eight = out["1"], out["8"]
    assert one[-1] == [1, 1] and eight[-1] == [8, 8]
    assert len(one[0]) == 3 and len(one[1]) == 3  # 2 deltas x 3 seeds = 6 episodes, padded to 8 and dropped
    for a, b in zip(one[:-1], eight[:-1], strict=True):
        assert all(abs(x - y) <= 1e-4 * max(1.0, abs(x)) for x, y in zip(a, b, strict=True)), (a, b)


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
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-c", TRAIN_SCRIPT, str(tmp_path)], env=env, cwd=root,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    losses = json.loads(proc.stdout.strip().splitlines()[-1])
    one, eight = losses["1"], losses["8"]
    assert len(one) == len(eight) == 2
    # same batches and dropout keys; only the reduction order of the gradient all-reduce differs
    assert all(abs(a - b) < 1e-3 * abs(a) for a, b in zip(one, eight, strict=True)), (one, eight)
