"""Options of :func:`silkjax.pipeline.fit_capture` that change its results."""

from __future__ import annotations

from dataclasses import dataclass

ALIGN_AUTO_PX = 0.25
"""``align="auto"`` translates the comb shots when their median offset from the open shots
exceeds this many pixels on either axis. Below it the resampling's blur at the threads' edges
costs about what the misregistration does; above it the misregistration dominates (a 0.6 px
offset doubles the mean ΔE00 of the synthetic satin, a 1.2 px one takes β from 10.7 to 8.1)."""


def aligns(align: bool | str, median_shift) -> bool:
    """Whether the comb shots are translated, for the `align` setting and the measured median
    shift ``(dy, dx)`` in pixels."""
    if align == "auto":
        return bool(max(abs(float(median_shift[0])), abs(float(median_shift[1]))) > ALIGN_AUTO_PX)
    if isinstance(align, bool):
        return align
    raise ValueError(f"FitSettings: `align` must be 'auto', True or False, got {align!r}")


@dataclass(frozen=True)
class FitSettings:
    """Options that change the results (a resumed run must use the same ones).

    **Fields:**

    - `distribution`: facet distribution, ``"gaussian"`` (the paper's), ``"beckmann"`` or ``"ggx"``.
    - `specular`: ``"shared"`` (one neutral β) or ``"per_band"``.
    - `fit_refractive_index`: fit n per pixel; ``None`` takes the dataset's ``[geometry]`` setting.
    - `align`: translate the comb shots onto the open shots by the measured median shift:
      ``"auto"`` (default) when that shift exceeds :data:`ALIGN_AUTO_PX` on either axis,
      ``True`` always, ``False`` never.
    - `ps_method`: photometric stereo, ``"suv"`` (specular-free, with a trimmed grey fallback
      below :data:`~silkjax.pipeline.normals.CHROMA_MIN`) or a method of
      :func:`silkjax.photometric.normals` on the grey signal: ``"robust"``, ``"irls"``,
      ``"trimmed"`` or ``"lstsq"``.
    - `max_steps`: Levenberg–Marquardt iteration limit.
    - `tile_rows`: rows per tile (``None``: sized by memory, :func:`silkjax.pipeline.tiles.tile_rows_for`).
    - `full_spectra`: also write ``spectra.exr`` with 61 channels.
    - `model`: reflection model, ``"paper"`` (the paper's fast path, following `distribution`
      and `specular`), a name of :data:`silkjax.models.MODELS`, several comma-separated, or
      ``"auto"`` (chosen per pixel by held-out views; :mod:`silkjax.pipeline.reflection`).
    - `normals`: ``"photometric"`` (the photometric-stereo or given normals) or ``"refine"``
      (refined inside the reflection fit, started from them).
    - `distant`: perspective captures (``[geometry] projection = "perspective"``) only: one
      light and view direction per frame and no per-pixel irradiance correction (the
      distant-light / orthographic approximation, for rigs that approximate it); default
      False: each rectified pixel's own directions, ``1/r²`` and the lamp's measured profile
      (:mod:`silkjax.pipeline.rectification`). Rectified captures are always distant.
    - `solver`: the Torrance–Sparrow fit's kernel (:data:`SOLVERS`): ``"batched"`` (pure JAX,
      the default and the reference) or ``"native"`` (the optional C++ kernel of
      :mod:`silkjax.native`, ``fit_torrance_sparrow(method="native")``: the same algorithm;
      the paper's model with a shared β and a fixed n only). Checked by :func:`check_solver`
      before anything is written.
    """

    distribution: str = "gaussian"
    specular: str = "shared"
    fit_refractive_index: bool | None = None
    align: bool | str = "auto"
    ps_method: str = "suv"
    max_steps: int = 50
    tile_rows: int | None = None
    full_spectra: bool = False
    model: str = "paper"
    normals: str = "photometric"
    distant: bool = False
    solver: str = "batched"


SOLVERS = ("batched", "native")
"""``--solver`` choices (:attr:`FitSettings.solver`)."""


def check_solver(settings: FitSettings, fit_refractive_index: bool) -> None:
    """Stop before any pixel is read when `settings.solver` is unknown, or is ``"native"`` and
    the native kernel cannot run this fit: not installed or not buildable here (the reason
    from :func:`silkjax.native.require`), or an option it does not support. Raises
    :class:`~silkjax.pipeline.PipelineError` with one line naming ``--solver``."""
    from silkjax.pipeline.errors import PipelineError
    from silkjax.pipeline.reflection import uses_family

    if settings.solver not in SOLVERS:
        raise PipelineError(
            f"--solver {settings.solver}: expected one of {', '.join(SOLVERS)} (default batched)"
        )
    if settings.solver == "batched":
        return
    fallback = "; use --solver batched (the default)"
    if uses_family(settings):
        raise PipelineError(
            "--solver native: only the paper's Torrance-Sparrow fit has a native kernel, not "
            f"--model {settings.model} / --normals {settings.normals}{fallback}"
        )
    try:
        from silkjax import native
    except ImportError as e:
        raise PipelineError(
            f"--solver native: this silkjax has no native kernel (silkjax.native: {e}){fallback}"
        ) from None
    try:
        native.check_options(settings.distribution, settings.specular, bool(fit_refractive_index))
    except ValueError as e:
        raise PipelineError(f"--solver native: {e}") from None
    try:
        native.require()
    except native.NativeUnavailableError as e:
        raise PipelineError(
            f"--solver native: the native kernel is not available: {e}{fallback}"
        ) from None
