"""Off-screen OpenGL for MuJoCo: osmesa where it is installed.

Kept free of heavy imports: :func:`use_osmesa` must run before MuJoCo's first import, which
``import torchrl`` (and so almost anything in this project) already makes.
"""
from __future__ import annotations

import ctypes.util
import os
import sys

__all__ = ["use_osmesa", "rendering_available"]


def use_osmesa() -> None:
    """Chooses MuJoCo's off-screen OpenGL (``MUJOCO_GL=osmesa``) when it is installed and nothing else is set.

    Call it before MuJoCo is first imported: MuJoCo reads ``MUJOCO_GL`` once, at import, and
    an osmesa import without the library would fail, so nothing is set where it is missing.
    """
    if "MUJOCO_GL" not in os.environ and ctypes.util.find_library("OSMesa") is not None:
        os.environ["MUJOCO_GL"] = "osmesa"


def rendering_available() -> tuple[bool, str]:
    """``(True, "")`` when MuJoCo can render off-screen here, else ``(False, why)``."""
    if ctypes.util.find_library("OSMesa") is None:
        return False, "libOSMesa is not installed (Debian/Ubuntu: apt-get install libosmesa6)"
    # MuJoCo fixed its backend when it was first imported; the environment may say otherwise since
    context = sys.modules.get("mujoco.gl_context")
    backend = context._MUJOCO_GL if context is not None else os.environ.get("MUJOCO_GL", "").lower().strip()
    if backend != "osmesa":
        return False, (f"MuJoCo's OpenGL backend is {backend or 'glfw'!r} (MUJOCO_GL): off-screen rendering here "
                       "needs MUJOCO_GL=osmesa set before MuJoCo is first imported")
    return True, ""
