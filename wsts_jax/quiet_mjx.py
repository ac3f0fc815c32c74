"""Import ``mujoco.mjx`` once, without its "Failed to import warp" lines.

``mujoco.mjx`` prints two such lines to stdout on import when NVIDIA Warp, an optional backend this project does
not use, is absent. Importing this module first (the env and behaviour packages do) keeps them off the CLI's
output; any real import error still raises.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401
