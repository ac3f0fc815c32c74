"""The planner's queued speed levers (issue 35), each beside today's default, on one card in one call.

Each variant runs ``bench_planning`` (hopper, EM-BS, TT's planning config, random weights at TT's size, 1 and 15
contexts, compile apart, median of 5) in its own process, so that an XLA flag applies to it alone:

=================  ===========================================================================
``default``        what the planner does today
``bf16``           bfloat16 compute (``--dtype bfloat16``: weights, activations and cache)
``bf16-cache``     float32 compute over a bfloat16 KV cache (``--cache-dtype bfloat16``)
``split-k-off``    XLA's split-K GEMMs off (``--xla_gpu_experimental_force_split_k=1``)
``share-0/1``      the beams' base cache shared across the E expansions, or copied to each
``autotune-0``     XLA's GPU autotuning off (``--xla_gpu_autotune_level=0``): the compile-time lever
=================  ===========================================================================

Writes every variant's cases as they finish (``--out``), and a summary: ms per planning call and the ratio to the
default at each batch.

    python -m benchmarks.bench_levers --out /tmp/bench/levers.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from benchmarks.common import device_info, write_json_atomic

#: name -> (extra bench_planning flags, extra XLA flags), in the order they run (most promising first).
VARIANTS: dict[str, tuple[list[str], str]] = {
    "default": ([], ""),
    "bf16": (["--dtype", "bfloat16"], ""),
    "bf16-cache": (["--cache-dtype", "bfloat16"], ""),
    "split-k-off": ([], "--xla_gpu_experimental_force_split_k=1"),
    "share-1": (["--share-prefix", "1"], ""),
    "share-0": (["--share-prefix", "0"], ""),
    "autotune-0": ([], "--xla_gpu_autotune_level=0"),
}


def summary(variants: dict[str, list[dict]]) -> list[str]:
    """One line per variant: ms per planning call at each batch and the ratio to ``default``'s."""
    base = {c["batch"]: c["median_s"] for c in variants.get("default", [])}
    lines = []
    for name, cases in variants.items():
        cells = []
        for c in sorted(cases, key=lambda c: c["batch"]):
            ratio = f" ({c['median_s'] / base[c['batch']]:.2f}x)" if c["batch"] in base else ""
            cells.append(f"{c['batch']:>3d} ctx {c['median_s'] * 1e3:7.1f} ms{ratio}, compile {c['compile_s']:.0f} s")
        lines.append(f"{name:12s} " + "; ".join(cells))
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--configs", default="hopper")
    parser.add_argument("--batches", default="1,15")
    parser.add_argument("--deadline-s", type=float, default=470.0, help="start no variant after this")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.variants.split(",")) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    start = time.time()
    record = {"device": device_info(), "configs": args.configs, "variants": {}, "errors": {}}
    for name in args.variants.split(","):
        if time.time() - start > args.deadline_s:
            print(f"deadline reached before {name}", flush=True)
            break
        flags, xla = VARIANTS[name]
        env = dict(os.environ)
        if xla:
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + xla).strip()
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "case.json")
            cmd = [sys.executable, "-m", "benchmarks.bench_planning", "--configs", args.configs, "--methods", "embs",
                   "--batches", args.batches, "--naive-batches=", "--repeats", "5", "--tag", name, "--out", out,
                   *flags]
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if proc.returncode != 0 or not os.path.exists(out):
                record["errors"][name] = proc.stderr[-2000:]
                print(f"{name}: failed\n{proc.stderr[-2000:]}", flush=True)
                continue
            with open(out) as f:
                record["variants"][name] = [dict(c, xla_flags=xla) for c in json.load(f)["cases"]]
        write_json_atomic(args.out, record)
        print(summary({name: record["variants"][name], "default": record["variants"].get("default", [])})[0],
              flush=True)
    record["summary"] = summary(record["variants"])
    write_json_atomic(args.out, record)
    print("\n".join(record["summary"]))


if __name__ == "__main__":
    main()
