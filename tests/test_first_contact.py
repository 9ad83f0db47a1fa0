"""A new user's first mistakes: one line naming the file or flag, exit status 1, nothing written.

Every command is run in-process through :func:`silkjax_cli.main.main`; each mistake is refused
before the command reads its inputs, so no test here fits, simulates or renders anything.
"""

from __future__ import annotations

import os
import warnings

import pytest

from silkjax_cli import common
from silkjax_cli.main import main


def _snapshot(root) -> set[str]:
    return {os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs} | {
        os.path.relpath(os.path.join(d, s), root) for d, ss, _ in os.walk(root) for s in ss
    }


def _refused(capsys, tmp_path, argv: list[str], *words: str) -> str:
    """Run `argv`; it must exit 1 with one error line holding `words` and write nothing."""
    before = _snapshot(tmp_path)
    rc = main(argv)
    out, err = capsys.readouterr()
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 1, (argv, out, err)
    assert len(lines) == 1, (argv, err)
    assert lines[0].startswith(f"silkjax {argv[0]}: error: "), err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert _snapshot(tmp_path) == before, argv
    return lines[0]


# each command with an output under ro/ (files and folders it would create)
WRITERS = {
    "calibrate": [
        "calibrate",
        "--responses",
        "r.csv",
        "--reference",
        "s.csv",
        "--out",
        "ro/c.json",
    ],
    "spectra": [
        "spectra",
        "--calibration",
        "cal.json",
        "--responses",
        "p.csv",
        "--out",
        "ro/s.csv",
    ],
    "normals": ["normals", "--images", "imgs", "--out", "ro/normals"],
    "fit": ["fit", "capture", "--out", "ro/fit"],
    "simulate": ["simulate", "ro/sim", "--size", "16"],
    "demo": ["demo", "ro/demo", "--size", "16"],
    "render": ["render", "maps", "--out", "ro/r.png"],
    "view": ["view", "maps", "--frames", "1", "--screenshot", "ro/v.png"],
    "example": ["example", "calibrate", "ro/ex"],
    "calibrate-camera": [
        "calibrate-camera",
        "imgs",
        "--board",
        "9x6,square=20,marker=15",
        "--out",
        "ro/camera.json",
    ],
    "capture": ["capture", "plan.toml", "--simulate", "--out", "ro/cap"],
    "bench recovery": ["bench", "recovery", "--json", "ro/b.json", "--size", "16"],
    "bench spectral": ["bench", "spectral", "--out", "ro/spectral"],
}


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_output_folder_without_write_permission(name, tmp_path, monkeypatch, capsys):
    """No write permission on the output's folder: refused before any work, naming the output
    and the folder (it used to end in a PermissionError traceback, after the work)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    real = common._can_write
    monkeypatch.setattr(common, "_can_write", lambda d: d != str(ro) and real(d))
    monkeypatch.chdir(tmp_path)
    argv = WRITERS[name]
    target = next(a for a in argv if a.startswith("ro/"))
    _refused(capsys, tmp_path, argv, target, "no permission to write", str(ro))


@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root may write anywhere"
)
def test_read_only_folder_really(tmp_path, monkeypatch, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    monkeypatch.chdir(tmp_path)
    try:
        _refused(capsys, tmp_path, WRITERS["calibrate"], "ro/c.json", "no permission to write")
        _refused(capsys, tmp_path, WRITERS["normals"], "ro/normals", "no permission to write")
    finally:
        ro.chmod(0o755)


FOLDER_OUTPUTS = {
    "normals": ["normals", "--images", "imgs", "--out", "a.txt"],
    "simulate": ["simulate", "a.txt", "--size", "16"],
    "demo": ["demo", "a.txt", "--size", "16"],
    "capture": ["capture", "plan.toml", "--simulate", "--out", "a.txt"],
    "bench spectral": ["bench", "spectral", "--out", "a.txt"],
}


@pytest.mark.parametrize("name", sorted(FOLDER_OUTPUTS))
def test_a_file_given_for_an_output_folder(name, tmp_path, monkeypatch, capsys):
    """A file where a folder is expected (was a NotADirectoryError traceback for normals, simulate,
    demo and bench spectral); the file is left alone."""
    (tmp_path / "a.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    _refused(capsys, tmp_path, FOLDER_OUTPUTS[name], "a.txt: is a file", "folder")
    assert (tmp_path / "a.txt").read_text() == "mine"


FILE_OUTPUTS = {
    "render": ["render", "maps", "--out", "d", "--force"],
    "spectra": ["spectra", "--calibration", "cal.json", "--responses", "p.csv", "--out", "d"],
    "calibrate": ["calibrate", "--responses", "r.csv", "--reference", "s.csv", "--out", "d"],
    "calibrate-camera": [
        "calibrate-camera",
        "imgs",
        "--board",
        "9x6,square=20,marker=15",
        "--out",
        "d",
        "--force",
    ],
    "view": ["view", "maps", "--frames", "1", "--screenshot", "d"],
    "bench recovery": ["bench", "recovery", "--json", "d", "--force"],
}


@pytest.mark.parametrize("name", sorted(FILE_OUTPUTS))
def test_a_folder_given_for_an_output_file(name, tmp_path, monkeypatch, capsys):
    """A folder where an output file is expected, even with --force (render --force used to end
    in an OpenImageIO traceback naming a temporary file)."""
    (tmp_path / "d").mkdir()
    monkeypatch.chdir(tmp_path)
    _refused(capsys, tmp_path, FILE_OUTPUTS[name], "d: is a folder", "file")


def test_bench_recovery_checks_its_json_before_the_work(tmp_path, monkeypatch, capsys):
    """`bench recovery --json` overwrote an existing file silently, and a missing folder failed
    with a traceback after minutes of fitting."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "r.json").write_text("{}")
    _refused(capsys, tmp_path, ["bench", "recovery", "--json", "r.json"], "r.json", "--force")
    assert (tmp_path / "r.json").read_text() == "{}"
    _refused(
        capsys, tmp_path, ["bench", "recovery", "--json", "no/r.json"], "no/r.json", "not exist"
    )


def test_view_screenshot_needs_frames_and_is_not_overwritten(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    _refused(
        capsys, tmp_path, ["view", "maps", "--screenshot", "v.png"], "--screenshot", "--frames"
    )
    (tmp_path / "v.png").write_bytes(b"mine")
    argv = ["view", "maps", "--frames", "2", "--screenshot", "v.png"]
    _refused(capsys, tmp_path, argv, "v.png: already exists", "--force")
    assert (tmp_path / "v.png").read_bytes() == b"mine"
    _refused(capsys, tmp_path, ["view", "maps", "--frames", "0"], "--frames 0", ">= 1")


def test_view_without_a_display_says_why_in_one_line(tmp_path, monkeypatch, capsys):
    """No display: one line with GLFW's reason and what to do instead (it was a GLFWError
    warning with its source line, then 'silkjax view: error: silkjax view: cannot start')."""
    import glfw
    import numpy as np

    from silkjax import render
    from silkjax_cli import cmd_render

    monkeypatch.setattr(
        cmd_render, "read_render_maps", lambda folder: {"normals": np.zeros((8, 8, 3))}
    )
    monkeypatch.setattr(render, "tint_note", lambda m: "")

    def no_display() -> bool:
        msg = "(65550) b'X11: The DISPLAY environment variable is missing'"
        warnings.warn(glfw.GLFWError(msg, 65550), stacklevel=1)
        return False

    monkeypatch.setattr(glfw, "init", no_display)
    line = _refused(capsys, tmp_path, ["view", str(tmp_path)], "DISPLAY environment variable")
    assert "error: silkjax view" not in line and "silkjax render" in line  # the prefix once


def test_an_os_error_is_one_line(tmp_path, monkeypatch, capsys):
    """Whatever the system refuses (a full disk, a permission lost mid-run) ends in one line
    naming the file, exit status 1, not a traceback."""
    from silkjax_cli import cmd_example

    def refuse(args):
        raise PermissionError(13, "Permission denied", "somewhere/frames.csv")

    monkeypatch.setattr(cmd_example, "cmd_example", refuse)
    line = _refused(capsys, tmp_path, ["example", "fit", str(tmp_path / "x")])
    assert line.endswith("error: somewhere/frames.csv: Permission denied")


def test_capture_refusing_its_folder_draws_no_progress_bar(tmp_path, monkeypatch, capsys):
    """The capture's bar was drawn (at 0 %) before the output folder was refused."""
    from silkjax_rig.plans import write_example_plan

    plan = write_example_plan(str(tmp_path / "plan"), size=16)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("")
    monkeypatch.chdir(tmp_path)
    _refused(
        capsys,
        tmp_path,
        ["capture", plan, "--simulate", "--out", "taken"],
        "taken: exists and is not empty",
    )


def test_a_folder_given_for_an_input_image(tmp_path):
    """`--open images` (the folder) was OpenImageIO's 'could not find a format reader'."""
    from silkjax.io.errors import DataError
    from silkjax.io.images import read_image

    with pytest.raises(DataError, match=r": is a folder, expected an image file$"):
        read_image(str(tmp_path))


def test_calibrate_camera_without_board_views_names_the_images(tmp_path, monkeypatch, capsys):
    """The refusal was prefixed twice ('silkjax calibrate-camera: error: calibrate-camera: ...')."""
    import numpy as np

    from silkjax.io.images import write_image

    for i in range(2):
        write_image(str(tmp_path / f"blank_{i}.png"), np.zeros((48, 64, 3), np.float32), bits=8)
    monkeypatch.chdir(tmp_path)
    argv = ["calibrate-camera", ".", "--board", "9x6,square=20,marker=15", "--out", "cam.json"]
    line = _refused(capsys, tmp_path, argv, "0 of 2 images show the board", "blank_0.png")
    assert "error: calibrate-camera:" not in line


def test_bench_spectral_replaces_its_own_earlier_run_only(tmp_path, monkeypatch, capsys):
    """A second `silkjax bench spectral` was refused ('folder exists'), where a second demo
    replaces its folder; a folder with anything else in it is still refused."""
    from silkjax_cli import spectral_demo

    def reached(*a, **k):
        raise RuntimeError("the experiment would run now")

    monkeypatch.setattr(spectral_demo, "experiment", reached)
    monkeypatch.chdir(tmp_path)
    own = tmp_path / "silkjax-bench-spectral"
    own.mkdir()
    for name in spectral_demo.OUTPUTS:
        (own / name).write_text("earlier run")
    _refused(capsys, tmp_path, ["bench", "spectral"], "the experiment would run now")
    (own / "notes.txt").write_text("mine")
    _refused(capsys, tmp_path, ["bench", "spectral"], "silkjax-bench-spectral", "--force")


def test_example_hints_name_outputs_after_the_example(tmp_path, monkeypatch, capsys):
    """The printed lines wrote into fixed folders (`normals`, `my-fit`, `my-capture`): the
    second example of a kind, or `example capture` after the README's `my-capture`, printed a
    line that stopped with 'folder exists'."""
    monkeypatch.chdir(tmp_path)
    hints = []
    for d in ("a", "b"):
        assert main(["example", "normals", d]) == 0
        hints.append([ln.split("--out ")[1] for ln in capsys.readouterr().out.splitlines()[1:]])
    assert hints == [["a-normals", "a-normals-from-ball"], ["b-normals", "b-normals-from-ball"]]
    assert not any((tmp_path / h).exists() for hs in hints for h in hs)


@pytest.mark.parametrize("name, why", [("silk", "no file extension"), ("silk.txt", ".txt")])
def test_render_output_without_an_image_format(name, why, tmp_path, monkeypatch, capsys):
    """`render --out silk` rendered, then failed naming a temporary file ('silk.tmp123')."""
    monkeypatch.chdir(tmp_path)
    _refused(capsys, tmp_path, ["render", "maps", "--out", name], f"{name}: ", why, ".png")
    argv = ["view", "maps", "--frames", "1", "--screenshot", name]
    _refused(capsys, tmp_path, argv, f"{name}: ", why)


def test_an_interrupted_fit_says_how_to_resume_once(tmp_path, monkeypatch, capsys):
    """Ctrl-C during a fit printed its resume advice and then a second 'interrupted' line."""
    import silkjax.pipeline as pipeline

    def interrupted(dataset, out, *a, **k):
        os.makedirs(os.path.join(out, pipeline.PARTIAL))
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "fit_capture", interrupted)
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "capture", "--out", "fit", "--quiet"]) == 130
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "run the same command again to resume" in lines[0], lines


def test_bench_recovery_refuses_a_bands_it_would_ignore(tmp_path, monkeypatch, capsys):
    """`bench recovery --bands 3` was accepted and ignored (it fits six bands and three)."""
    monkeypatch.chdir(tmp_path)
    _refused(capsys, tmp_path, ["bench", "recovery", "--bands", "3"], "--bands 3", "both")


def test_render_gpu_without_opengl_says_what_to_install(tmp_path, monkeypatch, capsys):
    """No EGL and no X display: moderngl's bare Exception was a two-part traceback."""
    import moderngl

    def no_gl(**kw):
        raise Exception("requested device index 0, but found 0 devices")  # moderngl's own type

    monkeypatch.setattr(moderngl, "create_standalone_context", no_gl)
    monkeypatch.chdir(tmp_path)
    argv = ["render", "maps", "--gpu", "--out", "silk.png"]
    _refused(capsys, tmp_path, argv, "--gpu: no OpenGL context", "found 0 devices", "drop --gpu")
