"""pef piped into a reader that stops early exits quietly: no BrokenPipeError traceback."""

import os
import subprocess
import sys
from pathlib import Path

TINY_TOML = Path(__file__).with_name("tiny.toml")


def _pef_into_closed_pipe(args: list[str]) -> subprocess.CompletedProcess:
    """Run pef with its stdout a pipe whose read end is closed before pef writes anything."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run([sys.executable, "-m", "endonav.pef.cli", *args], stdout=w,
                              stderr=subprocess.PIPE, text=True, timeout=300)
    finally:
        os.close(w)


def test_status_json_into_a_closed_pipe_exits_1_without_a_traceback(tmp_path):
    p = _pef_into_closed_pipe(["status", str(TINY_TOML), "--root", str(tmp_path), "--json"])
    assert "BrokenPipeError" not in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert "Exception ignored" not in p.stderr, p.stderr
    assert p.stderr.strip() == ""
    assert p.returncode == 1


def test_configs_and_the_status_table_into_a_closed_pipe_are_quiet_too(tmp_path):
    for args in (["configs"], ["status", str(TINY_TOML), "--root", str(tmp_path)]):
        p = _pef_into_closed_pipe(args)
        assert p.stderr.strip() == "", (args, p.stderr)
        assert p.returncode == 1, args


def test_status_json_piped_into_head_prints_its_first_line_and_nothing_on_stderr(tmp_path):
    cmd = (f"'{sys.executable}' -m endonav.pef.cli status '{TINY_TOML}' --root '{tmp_path}' "
           "--json | head -1")
    p = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0
    assert p.stdout == "[\n"
    assert p.stderr == ""


def test_an_open_pipe_gets_the_whole_output_and_exit_status_0(tmp_path):
    p = subprocess.run([sys.executable, "-m", "endonav.pef.cli", "status", str(TINY_TOML),
                        "--root", str(tmp_path), "--json"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("[") and p.stdout.rstrip().endswith("]")
