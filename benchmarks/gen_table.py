"""Markdown tables of behaviour-policy runs (the ``results.json`` files of ``benchmarks/gen_datasets.py``).

    python -m benchmarks.gen_table benchmarks/results/gen_*_cpu.json
"""

from __future__ import annotations

import argparse
import json

LEVELS = ("random", "medium", "expert")
#: Column order of the stage table (the order gen_datasets.py runs them); unknown stages go last.
STAGES = ("eval_random", "train", "eval_levels", "dataset_random", "dataset_medium", "dataset_medium-replay",
          "dataset_medium-expert", "dataset_expert")


def _device(blob: dict) -> str:
    dev = blob.get("device", {})
    return dev.get("gpu") or dev.get("device_kind", "?")


def level_rows(blobs: dict[str, dict]) -> list[str]:
    """One row per env: each level's mean ± std return over its episodes, and the training snapshot steps."""
    rows = ["| env | device | physics | random | medium | expert | episodes per level | medium / expert snapshot "
            "(env steps) |", "|---|---|---|---|---|---|---|---|"]
    for blob in blobs.values():
        for env_name, rec in blob.get("envs", {}).items():
            if not all(lvl in rec for lvl in LEVELS):
                continue
            cells = [f"{rec[lvl]['mean']:.1f} ± {rec[lvl]['std']:.1f}" for lvl in LEVELS]
            choice = rec.get("choice", {})
            rows.append(f"| {env_name} | {_device(blob)} | {blob['args']['physics']} | " + " | ".join(cells)
                        + f" | {rec['random']['n_episodes']} | {choice.get('medium_step')} / "
                          f"{choice.get('expert_step')} |")
    return rows


def dataset_rows(blobs: dict[str, dict]) -> list[str]:
    rows = ["| dataset | transitions | episodes | of which cut by the stream end | mean episode return | "
            "generate s | MB |", "|---|---|---|---|---|---|---|"]
    for blob in blobs.values():
        for env_name, rec in blob.get("envs", {}).items():
            for kind, ds in rec.get("datasets", {}).items():
                rows.append(f"| {env_name}-{kind} | {ds['n_transitions']:,} | {ds['n_episodes']:,} | "
                            f"{ds['n_forced_timeouts']} | {ds['episode_return_mean']:.1f} | {ds['generate_s']:.0f} | "
                            f"{ds['mb']:.1f} |")
    return rows


def stage_rows(blobs: dict[str, dict]) -> list[str]:
    """One row per env and device, one column per stage (seconds, compile included; the stages of several files
    of the same env, e.g. training and a later ``--policies`` dataset run, share a row); '–' where none ran."""
    merged: dict[tuple[str, str], dict] = {}
    for blob in blobs.values():
        for env_name, rec in blob.get("envs", {}).items():
            merged.setdefault((env_name, _device(blob)), {}).update(rec.get("stages_s", {}))
    stages = sorted({k for times in merged.values() for k in times}, key=_stage_order)
    rows = ["| env | device | " + " | ".join(stages) + " |", "|---|---|" + "---|" * len(stages)]
    for (env_name, device), times in merged.items():
        cells = [f"{times[k]:.0f}" if k in times else "–" for k in stages]
        rows.append(f"| {env_name} | {device} | " + " | ".join(cells) + " |")
    return rows


def _stage_order(stage: str) -> tuple[int, str]:
    return (STAGES.index(stage), stage) if stage in STAGES else (len(STAGES), stage)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+")
    args = parser.parse_args()
    blobs = {path: json.load(open(path)) for path in args.results}
    for rows in (level_rows(blobs), dataset_rows(blobs), stage_rows(blobs)):
        print("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
