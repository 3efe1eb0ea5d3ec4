"""Session set-up shared by the tests."""
from envs.offscreen import use_osmesa

# MuJoCo chooses its OpenGL backend at its first import, during collection: off-screen osmesa
# where it is installed (tests/test_watch.py renders), MuJoCo's default elsewhere.
use_osmesa()
