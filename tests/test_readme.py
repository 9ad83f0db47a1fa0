"""The README's "command line" section, run as written (issue 16).

The lines are extracted from README.md itself, so they cannot drift from what the README says.
They run top to bottom in one temporary folder outside the repository; each must exit 0 and
write the files its comment names after ``->``. The README states the fast variant used here,
derived mechanically from each line: ``--size 32`` in place of any ``--size N``, ``--frames 3
--screenshot`` added to ``view`` (run under Xvfb), ``--simulate`` in place of ``--port PORT``.

``silkjax`` lines run in-process (``silkjax_cli.main.main``: the commands then share compiled kernels,
which keeps the whole section within CI time); ``./dev`` lines and ``view`` run as real
subprocesses from the temporary folder.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
FAST_SIZE = "32"


@dataclass
class Line:
    number: int  # line in README.md where the command starts
    text: str  # the command, continuation lines joined
    outputs: list[str] = field(default_factory=list)  # files named after "->"


def command_lines(readme: str) -> list[Line]:
    """The command lines of the first ``sh`` block under ``## The command line``."""
    start = readme.index("\n## The command line\n")
    end = readme.find("\n## ", start + 1)
    section = readme[start : end if end > 0 else None]
    first = readme[:start].count("\n") + 1
    m = re.search(r"```sh\n(.*?)```", section, re.S)
    assert m, "README: no ```sh block in 'The command line'"
    base = first + section[: m.start(1)].count("\n")
    lines: list[Line] = []
    pending = ""
    pending_at = 0
    for i, raw in enumerate(m.group(1).split("\n")):
        if not raw.strip():
            continue
        code, _, comment = raw.partition(" #")
        if not pending:
            pending_at = base + i + 1
        if code.rstrip().endswith("\\"):
            pending += code.rstrip()[:-1] + " "
            continue
        text = " ".join((pending + code).split())
        pending = ""
        outputs = []
        if "->" in comment:
            outputs = [o.strip() for o in comment.split("->", 1)[1].split(",") if o.strip()]
        lines.append(Line(pending_at, text, outputs))
    return lines


def fast_variant(argv: list[str]) -> list[str]:
    """The README's stated fast variant of one command line."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a == "--size":
            out += [a, FAST_SIZE]
            next(it)
        elif a == "--port":
            out.append("--simulate")
            next(it)
        else:
            out.append(a)
    if out[:2] == ["silkjax", "view"]:
        out += ["--frames", "3", "--screenshot", "view.png"]
    return out


LINES = command_lines(README.read_text(encoding="utf-8"))


def _egl() -> bool:
    try:
        import moderngl

        moderngl.create_standalone_context(backend="egl").release()
        return True
    except Exception:
        return False


def _run(line: Line, cwd: Path) -> tuple[str, str]:
    """('ok' | 'fail' | 'skip', message)."""
    argv = fast_variant(shlex.split(line.text))
    if argv[0] == "./dev":
        p = subprocess.run(
            [str(REPO / "dev"), *argv[1:]], cwd=cwd, capture_output=True, text=True, timeout=600
        )
        return ("ok", p.stdout) if p.returncode == 0 else ("fail", p.stderr[-2000:])
    assert argv[0] == "silkjax", f"README line {line.number}: not a silkjax command: {line.text}"
    if argv[1] == "view":
        if shutil.which("xvfb-run") is None:
            return "skip", "xvfb-run not installed (./dev installs it when run as root)"
        p = subprocess.run(
            [
                "xvfb-run",
                "-a",
                "-s",
                "-screen 0 640x480x24",
                sys.executable,
                "-m",
                "silkjax_cli.main",
            ]
            + argv[1:],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=300,
        )
        return ("ok", p.stdout) if p.returncode == 0 else ("fail", p.stderr[-2000:])
    if "--gpu" in argv and not _egl():
        return "skip", "no headless OpenGL (EGL); ./dev installs Mesa EGL when run as root"
    from silkjax_cli.main import main

    try:
        rc = main(argv[1:])
    except SystemExit as e:
        rc = e.code
    return ("ok", "") if rc == 0 else ("fail", f"exit status {rc}")


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory):
    """Every line, in order, in one folder outside the repository: {number: (status, msg, s)}."""
    cwd = tmp_path_factory.mktemp("readme")
    assert REPO not in cwd.resolve().parents, "the README must run outside the repository"
    results = {}
    old = os.getcwd()
    os.chdir(cwd)
    try:
        for line in LINES:
            t0 = time.perf_counter()
            try:
                status, msg = _run(line, cwd)
            except Exception as e:  # a traceback is a failure of that line, not of the others
                status, msg = "fail", f"{type(e).__name__}: {e}"
            missing = [o for o in line.outputs if not (cwd / o).exists()]
            if status == "ok" and missing:
                status, msg = "fail", f"exited 0 but did not write {missing}"
            results[line.number] = (status, msg, time.perf_counter() - t0)
    finally:
        os.chdir(old)
    return results


def test_the_section_is_found_and_runnable():
    assert len(LINES) >= 10
    assert all(ln.text.split()[0] in ("silkjax", "./dev") for ln in LINES)
    # the mechanical fast variant changes only what the README says it changes
    assert fast_variant(["silkjax", "demo", "d", "--size", "512"]) == [
        "silkjax",
        "demo",
        "d",
        "--size",
        FAST_SIZE,
    ]
    assert fast_variant(["silkjax", "capture", "p.toml", "--port", "/dev/ttyUSB0"])[-1] == (
        "--simulate"
    )


@pytest.mark.parametrize("line", LINES, ids=[f"L{ln.number}:{ln.text[:40]}" for ln in LINES])
def test_readme_command_line(readme_run, line):
    status, msg, seconds = readme_run[line.number]
    if status == "skip":
        pytest.skip(f"README line {line.number}: {msg}")
    assert status == "ok", f"README line {line.number} `{line.text}` ({seconds:.1f} s): {msg}"


def test_dev_runs_in_the_callers_folder(tmp_path):
    """`path/to/dev silkjax …` from another folder: relative paths are the caller's."""
    name = f"readme-cwd-{os.getpid()}"
    p = subprocess.run(
        [str(REPO / "dev"), "silkjax", "example", "calibrate", name],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert (tmp_path / name / "chart_rgb6.csv").is_file()
    assert not (REPO / name).exists()
