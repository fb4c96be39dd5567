import os

os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.dirname(__file__), "..", "..", "..",
                                                      ".cache", "warp"))
import warp as wp  # noqa: E402

wp.config.quiet = True
import sys  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))  # devicesim_helpers (pytest runs in importlib mode)
