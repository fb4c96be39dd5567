"""Gymnasium registration: ``import endonav.devicesim`` registers endonav/Navigation-v0 lazily.

Each check runs in a fresh interpreter, where nothing else has imported the env module yet.
"""

import subprocess
import sys


def _fresh(code: str) -> list[str]:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    return [ln.removeprefix("RESULT ") for ln in r.stdout.splitlines()
            if ln.startswith("RESULT ")]


def test_importing_the_package_registers_the_id_without_importing_the_env_module():
    out = _fresh(
        "import sys, gymnasium as gym\n"
        "import endonav.devicesim\n"
        "spec = gym.spec('endonav/Navigation-v0')\n"
        "print('RESULT', spec.entry_point)\n"
        "print('RESULT', 'endonav.devicesim.env' in sys.modules)\n")
    assert out == ["endonav.devicesim.env:NavEnv", "False"]


def test_the_id_is_unknown_before_the_import_and_registered_once_after_the_env_module():
    out = _fresh(
        "import warnings\n"
        "import gymnasium as gym\n"
        "print('RESULT', 'endonav/Navigation-v0' in gym.registry)\n"
        "warnings.simplefilter('error')\n"
        "import endonav.devicesim.env\n"
        "import endonav.devicesim\n"
        "print('RESULT', gym.spec('endonav/Navigation-v0').entry_point)\n"
        "print('RESULT', sum(k.startswith('endonav/') for k in gym.registry))\n")
    assert out == ["False", "endonav.devicesim.env:NavEnv", "1"]
