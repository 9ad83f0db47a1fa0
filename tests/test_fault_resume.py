"""Fault injection on a resumable `silkjax fit`: damaged or foreign tiles, a state file this
silkjax cannot read, a full disk while a map is written, two runs into one folder. Each test
kills or breaks one run of a copy of the suite's 64x64 synthetic capture and resumes it.

Runs reuse the compiled programs of the suite's `synthetic_fit` (same tile shape).
"""

from __future__ import annotations

import errno
import json
import os
import shutil

import numpy as np
import pytest
from conftest import Kill, kill_at

from silkjax.io.images import read_image
from silkjax.pipeline import FitSettings, PipelineError, fit_capture
from silkjax.pipeline.state import PARTIAL

SETTINGS = FitSettings(tile_rows=16)  # the suite's synthetic_fit: 4 tiles of 16 rows
MAPS = ("diffuse.exr", "alpha.exr", "beta.exr", "mu.exr", "n.exr", "normals.exr", "valid.exr")


def same_maps(out, ref):
    for name in MAPS:
        np.testing.assert_array_equal(read_image(out / name), read_image(ref / name), err_msg=name)


def test_damaged_and_foreign_tiles_are_named_and_fitted_again(
    ds, synthetic_fit, tmp_path, no_figure_drawing
):
    """A truncated tile, an empty one, one of another tile size and one from another run's
    folder: each named and fitted again; the good tile is reused; the maps are the
    uninterrupted run's."""
    out, other = tmp_path / "out", tmp_path / "other"
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("fit:3"))
    # another run of the same capture with other options, killed after its first tile
    with pytest.raises(Kill):
        fit_capture(ds, other, FitSettings(tile_rows=16, max_steps=20), checkpoint=kill_at("fit:0"))
    tiles = out / PARTIAL / "tiles"
    t0 = (tiles / "tile_00000.npz").read_bytes()
    (tiles / "tile_00000.npz").write_bytes(t0[: len(t0) // 2])  # truncated
    (tiles / "tile_00001.npz").write_bytes(b"")  # zero bytes
    with np.load(tiles / "tile_00002.npz") as z:  # a tile of 8 rows (another --tile-rows)
        cut = {k: z[k] if k.startswith(("_", "obs")) else z[k][: 8 * 64] for k in z.files}
    np.savez(tiles / "tile_00002.npz", **cut)  # its run's key: only its size is wrong
    shutil.copy(other / PARTIAL / "tiles" / "tile_00000.npz", tiles / "tile_00003.npz")
    lines: list[str] = []
    fit_capture(ds, out, SETTINGS, echo=lines.append)
    why = {
        0: "unreadable (BadZipFile",
        1: "unreadable (EOFError",
        2: "holds 512 pixels per array",
        3: "fitted by another run",
    }
    for k, w in why.items():
        assert any(f"tile_0000{k}.npz: {w}" in x for x in lines), (k, lines)
    assert any("resuming: 0 of 4 tiles" in x for x in lines), lines
    same_maps(out, synthetic_fit[0])


@pytest.mark.parametrize("legacy", [False, True])
def test_good_tiles_are_reused(ds, synthetic_fit, tmp_path, monkeypatch, no_figure_drawing, legacy):
    """A resumed run's own tiles are reused, also those of a run started before tiles carried
    their run's key (`legacy`: neither its tiles nor its state have one)."""
    import silkjax.pipeline.state as st

    out = tmp_path / "out"
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("fit:1"))
    if legacy:
        for p in (out / PARTIAL / "tiles").iterdir():
            with np.load(p) as z:
                arrays = {k: z[k] for k in z.files if k != st.TILE_KEY}
            np.savez(p, **arrays)
        sp = out / PARTIAL / "run.json"
        doc = json.loads(sp.read_text())
        del doc["tile_key"]
        sp.write_text(json.dumps(doc))
    saved: list[str] = []
    real = st.save_npz
    monkeypatch.setattr(
        st, "save_npz", lambda p, **a: (saved.append(os.path.basename(p)), real(p, **a))
    )
    lines: list[str] = []
    fit_capture(ds, out, SETTINGS, echo=lines.append)
    assert saved == ["tile_00002.npz", "tile_00003.npz"], saved
    same_maps(out, synthetic_fit[0])


def _flip_data_byte(path, member):
    """One byte of `member`'s array data flipped (its zip directory and headers intact)."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        off = z.getinfo(member).header_offset
    b = bytearray(path.read_bytes())
    n = int.from_bytes(b[off + 26 : off + 28], "little")
    m = int.from_bytes(b[off + 28 : off + 30], "little")
    b[off + 30 + n + m + 300] ^= 0xFF
    path.write_bytes(bytes(b))


def test_a_tile_damaged_inside_is_named_removed_and_fitted_again(
    ds, synthetic_fit, tmp_path, no_figure_drawing
):
    """A tile whose data (not its headers) are damaged passes the resume's check; the maps
    stage's read finds the bad checksum: one line naming the tile, no map, the tile removed;
    the same command again fits it and gives the uninterrupted run's maps."""
    out = tmp_path / "out"
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("fit:3"))
    tile = out / PARTIAL / "tiles" / "tile_00002.npz"
    _flip_data_byte(tile, "alpha.npy")
    with pytest.raises(PipelineError, match=r"tile_00002\.npz: damaged .*run the same command"):
        fit_capture(ds, out, SETTINGS)
    assert not tile.exists() and not list(out.glob("*.exr"))
    lines: list[str] = []
    fit_capture(ds, out, SETTINGS, echo=lines.append)
    assert any("resuming: 3 of 4 tiles" in x for x in lines), lines
    same_maps(out, synthetic_fit[0])


@pytest.mark.parametrize("damage", ["future", "truncated"])
def test_a_state_this_silkjax_cannot_read_is_refused_and_kept(ds, tmp_path, damage):
    out = tmp_path / "out"
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("fit:1"))
    sp = out / PARTIAL / "run.json"
    doc = json.loads(sp.read_text())
    if damage == "future":
        sp.write_text(json.dumps(doc | {"schema": "silkjax.fit-state/99"}))
    else:
        text = sp.read_text()
        sp.write_text(text[: len(text) // 2])
    before = sp.read_bytes()
    with pytest.raises(PipelineError, match="run.json") as e:
        fit_capture(ds, out, SETTINGS)
    msg = str(e.value)
    assert "\n" not in msg and "--force" in msg, msg
    assert sp.read_bytes() == before
    assert sorted(os.listdir(out / PARTIAL / "tiles")) == ["tile_00000.npz", "tile_00001.npz"]
    with pytest.raises(Kill):  # --force starts over
        fit_capture(ds, out, SETTINGS, force=True, checkpoint=kill_at("state"))
    assert json.loads(sp.read_text())["schema"] == doc["schema"]


def test_disk_full_while_writing_a_map_resumes_to_the_same_maps(
    ds, synthetic_fit, tmp_path, monkeypatch, no_figure_drawing
):
    from silkjax.io.images import RowWriter

    real = RowWriter.write_rows
    rows = {"n": 0}

    def full(self, a):
        rows["n"] += 1
        if rows["n"] > 9:
            raise OSError(errno.ENOSPC, "No space left on device", self.path)
        real(self, a)

    out = tmp_path / "out"
    monkeypatch.setattr(RowWriter, "write_rows", full)
    with pytest.raises(PipelineError, match="no space left on the device") as e:
        fit_capture(ds, out, SETTINGS)
    assert "the fitted tiles are kept" in str(e.value)
    left = sorted(os.listdir(out))
    assert not [n for n in left if n.endswith(".exr") or ".tmp" in n], left  # no half a map
    assert len(os.listdir(out / PARTIAL / "tiles")) == 4
    monkeypatch.setattr(RowWriter, "write_rows", real)
    fit_capture(ds, out, SETTINGS)
    same_maps(out, synthetic_fit[0])


def test_output_in_a_folder_not_made_yet(ds, tmp_path):
    out = tmp_path / "new" / "deeper" / "out"
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("state"))
    assert (out / PARTIAL / "run.json").is_file()


def test_a_second_run_into_the_same_folder_is_refused(
    ds, synthetic_fit, tmp_path, no_figure_drawing
):
    out = tmp_path / "out"
    seen: list[str] = []

    def second(point):
        if point == "fit:1":
            with pytest.raises(PipelineError, match="another") as e:
                fit_capture(ds, out, SETTINGS)
            seen.append(str(e.value))

    fit_capture(ds, out, SETTINGS, checkpoint=second)
    assert len(seen) == 1 and str(out) in seen[0] and "\n" not in seen[0], seen
    same_maps(out, synthetic_fit[0])


def test_a_resume_keeps_its_own_automatic_tile_size(
    ds, synthetic_fit, tmp_path, monkeypatch, no_figure_drawing
):
    """Without --tile-rows the tile size is chosen from the memory budget; a resume (by a
    silkjax whose budget or rule changed) keeps the size its tiles were fitted with."""
    import silkjax.pipeline.run as run
    import silkjax.pipeline.state as st

    out = tmp_path / "out"
    monkeypatch.setattr(run, "tile_rows_for", lambda *a: 16)
    with pytest.raises(Kill):
        fit_capture(ds, out, FitSettings(), checkpoint=kill_at("fit:1"))
    monkeypatch.setattr(run, "tile_rows_for", lambda *a: 32)
    saved: list[str] = []
    real = st.save_npz
    monkeypatch.setattr(
        st, "save_npz", lambda p, **a: (saved.append(os.path.basename(p)), real(p, **a))
    )
    fit_capture(ds, out, FitSettings())
    assert saved == ["tile_00002.npz", "tile_00003.npz"], saved
    same_maps(out, synthetic_fit[0])


def test_force_and_resume_leave_the_users_temporary_looking_files(ds, synthetic_fit, tmp_path):
    """A killed fit's temporary files are removed (a map's ``mu.tmpPID.exr``, the summary's
    ``summary.json.tmp``), but a file of the user's in the output folder that only looks
    temporary is not the fit's: --force and a resume removed ``notes.tmp`` and
    ``data.tmp2.csv`` too."""
    out = tmp_path / "o"
    shutil.copytree(synthetic_fit[0], out)
    mine = {"notes.tmp": "mine", "data.tmp2.csv": "a,b"}
    for name, text in mine.items():
        (out / name).write_text(text)
    ours = [out / "mu.tmp4242.exr", out / "summary.json.tmp", out / "heldout.tmp77.exr"]
    for p in ours:
        p.write_bytes(b"\0" * 100)
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, force=True, checkpoint=kill_at("state"))
    assert sorted(os.listdir(out)) == sorted([PARTIAL, *mine])
    (out / "alpha.tmp99.exr").write_bytes(b"\0")  # as a kill in the maps stage leaves
    with pytest.raises(Kill):  # the resume removes the fit's debris only
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("calibrate"))
    assert sorted(n for n in os.listdir(out) if ".tmp" in n) == sorted(mine)
    for name, text in mine.items():
        assert (out / name).read_text() == text


def test_a_file_system_without_flock_runs_unlocked(ds, tmp_path, monkeypatch):
    """flock failing for another reason than a holder (ENOLCK on some network file systems)
    is no second run: the fit goes on without the lock."""
    import fcntl

    def flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", flock)
    out = tmp_path / "out"
    with pytest.raises(Kill):
        fit_capture(ds, out, SETTINGS, checkpoint=kill_at("state"))
    assert (out / PARTIAL / "run.json").is_file()
