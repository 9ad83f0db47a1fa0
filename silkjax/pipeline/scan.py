"""The scan stage: every frame's pixels read once, before any fitting."""

from __future__ import annotations

import hashlib
import math
import statistics
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from silkjax.pipeline.checks import hint
from silkjax.pipeline.errors import PipelineError
from silkjax.pipeline.frames import FrameReader
from silkjax.pipeline.progress import StageProgress


@dataclass
class ScanResult:
    """What the scan found.

    **Fields:**

    - `frames`: per frame path, ``{"file", "kind", "shot", "saturated_fraction", "mean"}``.
    - `crops`: per sample frame path, a central grey crop ``(c, c)`` for registration.
    - `hashes`: per frame (name relative to the dataset), its content hash (of the kind
      `frame_hash` names: :data:`FRAME_HASHES`).
    """

    frames: dict[str, dict] = field(default_factory=dict)
    crops: dict[str, np.ndarray] = field(default_factory=dict)
    hashes: dict[str, str] = field(default_factory=dict)
    frame_hash: str = ""


FRAME_HASH = "xxh3-128:file"
"""The frames' content hash: XXH3-128 of each frame file's bytes (hex, 32 digits). A 16-bit strip
TIFF's bytes are hashed as the scan reads its compressed strips anyway (no second pass); any
other file is read once more. ~8 GB/s against SHA-256's 1.3 on the decoded pixels, which are
~2.3x the bytes (2026-12-16); it detects any edit of a frame between a kill and a resume (an
edit of the file's metadata only counts too)."""
LEGACY_FRAME_HASH = "sha256-128:pixels"
"""How runs started before :data:`FRAME_HASH` hashed their frames (their saved state has no
``frame_hash`` field): SHA-256 of the decoded float32 pixels, truncated to 128 bits. A resumed
run of that kind is checked the same way, so it resumes as before."""
FRAME_HASHES = (FRAME_HASH, LEGACY_FRAME_HASH)
"""The frame hash kinds this silkjax computes."""


def frame_hash_kind(out: str, state: dict) -> str:
    """The frame hash kind of a run's state: its ``frame_hash`` field; a state without one
    that holds frame hashes is :data:`LEGACY_FRAME_HASH`; a state without frame hashes yet (a
    new run, or one killed in the scan) takes :data:`FRAME_HASH`.

    **Raises:** :class:`silkjax.pipeline.state.InputChanged` (the folder is left as it is) for
    a kind this silkjax does not compute.
    """
    from silkjax.pipeline.state import InputChanged

    if state.get("frames") is None:
        return FRAME_HASH
    kind = state.get("frame_hash", LEGACY_FRAME_HASH)
    if kind not in FRAME_HASHES:
        raise InputChanged(
            f"{out}: the interrupted run hashed its frames as {kind!r}, which this silkjax "
            f"cannot check (it knows {', '.join(FRAME_HASHES)}); resume it with the silkjax "
            "that started it, or pass --force to refit from scratch"
        )
    return kind


NO_SIGNAL = 0.002
"""A frame's mean must exceed its dark's by this fraction of full scale."""
NEGATIVE = -1e-3
"""Raw levels below this are negative (float frames only; integer ones cannot be)."""
WHITE_MAX = 1.5
"""The sample views' median reflectance factor (whole-frame mean, white-normalised) above which
the white reference is darker than the sample."""
REFLECTANCE_RANGE = (1e-3, 20.0)
"""A frame's whole-frame mean reflectance factor outside this range contradicts its exposure."""
PAIR_RATIO = 4.0
"""Open and comb shots of one view whose mean reflectance factors differ more than this: one
of their exposures is wrong."""


SCAN_THREADS = 2
"""Frames the scan reads at once (each in a thread of its own)."""


@dataclass
class _FrameStats:
    bad: int = 0
    first: tuple | None = None
    sat: int = 0
    total: int = 0
    mean: float = 0.0
    neg: int = 0
    neg_first: tuple | None = None
    lowest: float = 0.0
    crop: np.ndarray | None = None
    digest: str = ""
    ball_light: np.ndarray | None = None


def _frame_stats(
    cap, f, band_rows: int, c: int, ball=None, frame_hash: str = FRAME_HASH
) -> _FrameStats:
    """One frame read band by band (a reader of its own: this runs in a scan thread): counts of
    non-finite, saturated and negative pixels, the sum of its levels, its content hash (of kind
    `frame_hash`), for a sample frame the central ``(c, c)`` grey crop and, for an open-shot
    ball frame with `ball` ``(box, mask box)`` given, the light direction found on the ball
    (:func:`silkjax.pipeline.lights.ball_light`; ``None`` where that fails: the lights stage
    then reads the frame itself and says why)."""
    from silkjax.io.images import RowReader
    from silkjax.pipeline.lights import ball_grey, ball_light

    H, W = cap.height, cap.width
    cy0, cx0 = (H - c) // 2, (W - c) // 2
    st = _FrameStats(crop=np.zeros((c, c), np.float32) if f.kind == "sample" else None)
    grey = None
    if ball is not None and f.kind == "ball" and f.shot == "open":
        (by0, by1, bx0, bx1), _ = ball
        grey = np.empty((by1 - by0, bx1 - bx0), np.float64)
    pixels = frame_hash == LEGACY_FRAME_HASH
    if pixels:  # the decoded pixels' bytes, as runs started before FRAME_HASH
        digest = hashlib.sha256()
    else:
        import xxhash

        digest = xxhash.xxh3_128()
    # read forward through one open file, as FrameReader.raw does (the same values)
    reader = RowReader(
        f.path,
        channels=cap.channels[f.path],
        demosaic=cap.demosaic,
        hasher=None if pixels else digest,
    )
    # unsigned integer files (16-bit TIFF, 8-bit, RAW) hold finite, non-negative values: only
    # the saturation test's channel extreme is needed for them
    unsigned = bool(getattr(reader, "unsigned", False))
    buf = np.empty((min(band_rows, H), W, len(cap.channels[f.path])), np.float32)
    ext = np.empty(buf.shape[:2], np.float32)
    try:
        for y0 in range(0, H, band_rows):
            y1 = min(H, y0 + band_rows)
            # one buffer for every band (nothing below keeps a view of it)
            px = np.ascontiguousarray(reader.read(y0, y1, out=buf[: y1 - y0]))
            if pixels:
                digest.update(memoryview(px).cast("B"))  # no copy
            # per-pixel channel minimum and maximum as element-wise operations on the channel
            # planes: NumPy's reductions over a last axis of 3 are ~15x slower
            extreme = np.minimum if f.kind != "white" else np.maximum
            if unsigned:
                low = px[..., 0]
                if px.shape[2] > 1:  # into one buffer for every band
                    low = extreme(low, px[..., 1], out=ext[: y1 - y0])
                    for k in range(2, px.shape[2]):
                        extreme(low, px[..., k], out=low)
                high = low
            else:
                low, high = px[..., 0], px[..., 0]
                for k in range(1, px.shape[2]):
                    low, high = np.minimum(low, px[..., k]), np.maximum(high, px[..., k])
                fin = np.isfinite(low) & np.isfinite(high)  # NaN propagates; +-inf shows in one
                if not fin.all():
                    nb = np.argwhere(~fin)
                    st.bad += len(nb)
                    if st.first is None:
                        st.first = (int(nb[0][0]) + y0, int(nb[0][1]))
                    continue
            # saturated: every channel (any channel of a white frame) at or above the level
            s = (low if f.kind != "white" else high) >= cap.saturation
            st.sat += int(s.sum())
            st.total += s.size
            st.mean += float(px.sum(dtype=np.float64))
            nn = None if unsigned else low < NEGATIVE
            if nn is not None and nn.any():
                st.neg += int(nn.sum())
                st.lowest = min(st.lowest, float(low.min()))
                if st.neg_first is None:
                    q = np.argwhere(nn)[0]
                    st.neg_first = (int(q[0]) + y0, int(q[1]))
            if st.crop is not None:
                a, b = max(y0, cy0), min(y1, cy0 + c)
                if a < b:
                    st.crop[a - cy0 : b - cy0] = px[a - y0 : b - y0, cx0 : cx0 + c].mean(axis=2)
            if grey is not None:
                a, b = max(y0, by0), min(y1, by1)
                if a < b:
                    grey[a - by0 : b - by0] = ball_grey(px[a - y0 : b - y0], bx0, bx1)
        reader.finish_hash()
    finally:
        reader.close()
    st.digest = digest.hexdigest()[:32]
    if grey is not None and not st.bad:
        try:
            st.ball_light = ball_light(grey, ball[1])
        except Exception:  # the lights stage reads the frame again and reports the problem
            st.ball_light = None
    return st


def _ball(cap, mask: np.ndarray | None):
    """``(ball box, the mask's box)`` for the lights the scan finds on the ball frames, or
    ``None`` (no ball frames, no photometric-stereo frames, an unusable mask: the lights
    stage reads and reports)."""
    from silkjax.pipeline.lights import ball_box

    if cap.ball_mask is None or not cap.of("ps", "open") or not cap.of("ball", "open"):
        return None
    if getattr(cap, "rig", None) is not None:  # perspective: the lights come from rectified frames
        return None
    try:
        if mask is None:
            from silkjax.io.images import read_image

            mask = read_image(cap.ball_mask, colorspace="linear").max(axis=2) > 0.5
        if mask.shape != (cap.height, cap.width) or mask.sum() < 50:
            return None
        y0, y1, x0, x1 = box = ball_box(mask)
        return box, mask[y0:y1, x0:x1]
    except Exception:  # the lights stage reads the mask again and names the problem
        return None


def scan(
    cap,
    reader: FrameReader,
    progress: StageProgress,
    band_rows: int = 256,
    *,
    accept: frozenset[str] = frozenset(),
    checkpoint=None,
    plausible: bool = True,
    ball_mask: np.ndarray | None = None,
    frame_hash: str = FRAME_HASH,
) -> ScanResult:
    """Read every frame once: non-finite pixels, all-saturated frames, negative levels and the
    :func:`plausibility` checks are errors; returns per-frame statistics, content hashes and
    central grey crops of the sample views for registration. `plausible=False` leaves
    :func:`plausibility` to the caller. The light directions on the mirrored ball's frames
    are found in the same read and left in ``reader.ball_lights`` for the lights stage
    (`ball_mask`: the ball's mask ``(H, W)`` where already read; else it is read here).
    `frame_hash`: the kind of content hash (:data:`FRAME_HASHES`; a resumed run's own,
    :func:`frame_hash_kind`)."""
    if frame_hash not in FRAME_HASHES:
        raise ValueError(f"scan: `frame_hash` must be one of {FRAME_HASHES}, got {frame_hash!r}")
    H, W = cap.height, cap.width
    c = min(512, H, W)
    res = ScanResult(frame_hash=frame_hash)
    frames = list(cap.frames)
    ball = _ball(cap, ball_mask)
    with (
        progress.bar(len(frames), "scan", "frame") as bar,
        ThreadPoolExecutor(SCAN_THREADS) as pool,
    ):
        # frames are read SCAN_THREADS at a time (decoding releases the GIL); their results are
        # checked and recorded in frames.csv order, so errors and checkpoints come as before
        submit = lambda k: pool.submit(  # noqa: E731
            _frame_stats, cap, frames[k], band_rows, c, ball, frame_hash
        )
        pending = [submit(k) for k in range(min(SCAN_THREADS, len(frames)))]
        for k, f in enumerate(frames):
            st = pending.pop(0).result()
            if k + SCAN_THREADS < len(frames):
                pending.append(submit(k + SCAN_THREADS))
            bad, first, sat, total = st.bad, st.first, st.sat, st.total
            mean, neg, neg_first, lowest, crop = st.mean, st.neg, st.neg_first, st.lowest, st.crop
            where = f"{f.path} (frames.csv line {f.line})"
            if bad:
                raise PipelineError(
                    f"{where}: {bad} non-finite (NaN or inf) pixel(s), the first at row {first[0]}, "
                    f"column {first[1]}; re-export the frame (silkjax masks saturation itself)"
                )
            if f.kind == "white" and sat > 0.001 * max(total, 1):
                raise PipelineError(
                    f"{where}: the white reference is saturated at {sat} pixel(s) "
                    f"({100 * sat / max(total, 1):.2f} %); shoot it with a shorter exposure"
                )
            if total and sat >= 0.99 * total:
                raise PipelineError(
                    f"{where}: {100 * sat / total:.1f} % of the pixels are saturated (>= "
                    f"{cap.saturation:g} of full scale); retake the frame with a shorter exposure"
                )
            if neg and "negative" not in accept:
                raise PipelineError(
                    f"{where}: {neg} pixel(s) with negative levels, the lowest {lowest:.3g}, the "
                    f"first at row {neg_first[0]}, column {neg_first[1]}: raw frames are never "
                    "negative (was it dark-subtracted already?) " + hint("negative")
                )
            res.frames[f.path] = {
                "file": f.file,
                "kind": f.kind,
                "shot": f.shot,
                "saturated_fraction": sat / max(total, 1),
                "mean": mean / max(total * 3, 1),
            }
            res.hashes[f.file] = st.digest
            if st.ball_light is not None:
                reader.ball_lights[f.path] = (ball[0], st.ball_light)
            if crop is not None:
                res.crops[f.path] = crop
            bar.update(1)
            if checkpoint is not None:
                checkpoint(f"scan:{f.file}")
    if plausible:
        plausibility(cap, res.frames, accept)
    return res


def _reflectance(cap, stats: dict) -> tuple[dict, dict, dict]:
    """Per frame: mean level above its dark; per shot: the white level (per second at
    reflectance 1); per non-dark frame: its whole-frame mean reflectance factor."""
    dark = {}
    for f in cap.frames:
        if f.kind != "dark":
            ds = cap.dark_for(f)
            dark[f.path] = float(np.mean([stats[d.path]["mean"] for d in ds]))
    signal = {p: stats[p]["mean"] - d for p, d in dark.items()}
    level = {}
    for shot in cap.shots:
        lv = [
            signal[w.path]
            / (w.exposure_s * max(math.cos(math.radians(w.theta_l)), 1e-6) * cap.white_reflectance)
            for w in cap.of("white", shot)
        ]
        level[shot] = float(np.mean(lv))
    refl = {
        f.path: signal[f.path] / (f.exposure_s * level[f.shot])
        for f in cap.frames
        if f.kind in ("sample", "ps", "chart") and level[f.shot] > 0
    }
    return signal, level, refl


def plausibility(cap, stats: dict, accept: frozenset[str] = frozenset()) -> None:
    """Frame levels that cannot be right, each a :class:`PipelineError` naming the frame and the
    evidence unless `accept` holds the check's name: no signal above the dark (or a dark
    brighter than the frame), a white reference darker than the sample, a level that
    contradicts the frame's exposure_s."""
    dark_of = {f.path: cap.dark_for(f) for f in cap.frames if f.kind != "dark"}
    signal, level, refl = _reflectance(cap, stats)
    where = lambda f: f"{f.path} (frames.csv line {f.line})"  # noqa: E731
    order = sorted(
        (f for f in cap.frames if f.kind not in ("dark", "ball")),
        key=lambda f: f.kind != "white",  # a bad white frame explains the others
    )
    if "no-signal" not in accept:
        for f in order:
            m, s = stats[f.path]["mean"], signal[f.path]
            ds = dark_of[f.path]
            if m < NO_SIGNAL:
                what = "the white reference" if f.kind == "white" else f"this {f.kind} frame"
                raise PipelineError(
                    f"{where(f)}: {what} has no signal: it is black (mean level {m:.4f}; a lens "
                    "cap, a light that did not fire, a wrong file?) " + hint("no-signal")
                )
            if s < -NO_SIGNAL:
                raise PipelineError(
                    f"{where(f)}: its dark frame {ds[0].file} (mean level "
                    f"{m - s:.4f}) is brighter than the frame itself ({m:.4f}): are the dark and "
                    "signal frames swapped? " + hint("no-signal")
                )
            if s < NO_SIGNAL:
                what = "the white reference" if f.kind == "white" else f"this {f.kind} frame"
                raise PipelineError(
                    f"{where(f)}: {what} has no signal: mean level {m:.4f}, its dark "
                    f"{ds[0].file} {m - s:.4f} (a lens cap, a light that did not fire, the dark "
                    "frame given twice?) " + hint("no-signal")
                )
    samples = [refl[f.path] for f in cap.of("sample") if f.path in refl]
    if samples and "white-level" not in accept:
        med = statistics.median(samples)
        if med > WHITE_MAX:
            whites = ", ".join(w.file for w in cap.of("white"))
            raise PipelineError(
                f"white reference {whites}: darker than the sample: the sample views' median "
                f"reflectance factor is {med:.2f} against the white's {cap.white_reflectance:g} "
                "(white frame underexposed, or its exposure_s too long?) " + hint("white-level")
            )
    if "exposure" in accept:
        return
    lo, hi = REFLECTANCE_RANGE
    for f in cap.frames:
        r = refl.get(f.path)
        if r is None or signal[f.path] < NO_SIGNAL:
            continue
        if not lo <= r <= hi:
            raise PipelineError(
                f"{where(f)}: level {signal[f.path]:.4f} above dark at exposure_s = "
                f"{f.exposure_s:g} s is a reflectance factor of {r:.3g} against the white "
                f"reference; the frame's exposure_s is likely wrong " + hint("exposure")
            )
    if "comb" in cap.shots:
        by_shot = {
            s: statistics.median([refl[g[s].path] for g in cap.sample_geometries()])
            for s in cap.shots
        }
        for g in cap.sample_geometries():
            a, b = refl[g["open"].path], refl[g["comb"].path]
            if min(a, b, by_shot["open"], by_shot["comb"]) <= 0:
                continue  # a frame without signal (accepted above)
            ratio = (a / by_shot["open"]) / (b / by_shot["comb"])
            if not 1 / PAIR_RATIO <= ratio <= PAIR_RATIO:
                # the frame farther from its shot's typical level is the suspect
                f = (
                    g["open"]
                    if abs(math.log(a / by_shot["open"])) > abs(math.log(b / by_shot["comb"]))
                    else g["comb"]
                )
                other = g["comb"] if f is g["open"] else g["open"]
                raise PipelineError(
                    f"{where(f)}: reflectance factor {refl[f.path]:.3g} at exposure_s = "
                    f"{f.exposure_s:g} s, but {refl[other.path]:.3g} in {other.file}, the other "
                    f"shot of the same view ({max(ratio, 1 / ratio):.1f}x apart relative to the "
                    "other views): its exposure_s is likely wrong " + hint("exposure")
                )
