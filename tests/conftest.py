import os
import tempfile

# pygame (human rendering) without a display.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

# numba's cache (the ``cache=True`` functions) in a folder of the system's temporary directory, not in the package
# folders' __pycache__. numba reads NUMBA_CACHE_DIR when it is imported (numba.core.config), which is after this
# file is; the worker processes tests start inherit it. The folder outlives the session (one per user), so that a
# session does not compile every function again (about a minute).
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"coopenv-tests-numba-{os.getuid()}"))
