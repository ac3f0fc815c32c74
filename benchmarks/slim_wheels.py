"""Slim the mujoco and mujoco-mjx wheels in ``.whl/`` (run by ``fetch_wheels.sh``).

What importing mujoco and mjx for simulation never loads leaves the wheel, and its RECORD lines with it: the
studio and viewers under ``mujoco/experimental/``, the Filament renderer, and mjx's test models and meshes. The
wheels go from about 35 MB to about 20 MB, room in the 64 MiB that travels to a GPU call for the campaign's
models and training states.

    python -m benchmarks.slim_wheels [.whl]
"""

from __future__ import annotations

import glob
import os
import sys
import zipfile

DROP = ("mujoco/experimental/", "mujoco/mjx/test_data/", "mujoco/_render_filament", "mujoco/mjrf.py",
        "mujoco/rendering/filament/")


def slim(path: str, drop: tuple[str, ...] = DROP) -> tuple[int, int]:
    """Rewrite the wheel at ``path`` without the entries under ``drop``; returns (bytes before, after)."""
    before = os.path.getsize(path)
    tmp = path + ".tmp"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            if info.filename.startswith(drop):
                continue
            data = src.read(info)
            if info.filename.endswith(".dist-info/RECORD"):
                lines = data.decode().splitlines(keepends=True)
                data = "".join(line for line in lines if not line.startswith(drop)).encode()
            dst.writestr(info, data)
    os.replace(tmp, path)
    return before, os.path.getsize(path)


def main(argv: list[str] | None = None) -> None:
    folder = (argv or sys.argv[1:] or [".whl"])[0]
    paths = glob.glob(os.path.join(folder, "mujoco-*.whl")) + glob.glob(os.path.join(folder, "mujoco_mjx-*.whl"))
    for path in sorted(paths):
        before, after = slim(path)
        print(f"slimmed {os.path.basename(path)}: {before / 1e6:.1f} -> {after / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
