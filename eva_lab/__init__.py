"""eva-lab: the ω-EVA model (Envision-Verify-Act) and its life cycle; see docs/architecture.md.

Importing the package sets the one process-wide setting that must precede every MuJoCo import:
``MUJOCO_GL=egl`` (off-screen rendering without a display), unless the user chose another
backend. Every module of the project imports ``eva_lab`` (directly or through its own package's
``__init__``) before it imports ``mujoco``, so no other module sets it.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
