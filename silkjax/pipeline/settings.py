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
    - `solver`: the Torrance–Sparrow fit's kernel (:data:`SOLVERS`): ``"auto"`` (the default:
      ``"native"`` where it can run this fit, else ``"batched"``; :func:`resolve_solver`),
      ``"batched"`` (pure JAX, the reference, and the kernel of every other fit) or
      ``"native"`` (the optional C++ kernel of :mod:`silkjax.native`,
      ``fit_torrance_sparrow(method="native")``: the same algorithm, the same result codes; the
      paper's model with a shared β and a fixed n, on a CPU). Checked by :func:`check_solver`
      before anything is written; the run's state and summary record the kernel that ran.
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
    solver: str = "auto"


SOLVERS = ("auto", "batched", "native")
"""``--solver`` choices (:attr:`FitSettings.solver`)."""


def _native_problem(
    settings: FitSettings, fit_refractive_index: bool, auto: bool = False, echo=None
) -> str | None:
    """Why the native kernel cannot (or, for `auto`, should not) run this fit: one clause
    naming what to change, or None. The kernel runs on the host CPU whatever JAX's devices;
    `auto` leaves a fit to the JAX kernel where JAX's default device is an accelerator.
    Loads the kernel, building it on a machine's first use: `echo` (if given) is told first."""
    from silkjax.pipeline.reflection import uses_family

    if uses_family(settings):
        return (
            "only the paper's Torrance-Sparrow fit has a native kernel, not "
            f"--model {settings.model} / --normals {settings.normals}"
        )
    try:
        from silkjax import native
    except ImportError as e:
        return f"this silkjax has no native kernel (silkjax.native: {e})"
    try:
        native.check_options(settings.distribution, settings.specular, bool(fit_refractive_index))
    except ValueError as e:
        return str(e)
    if auto:
        import jax

        if jax.default_backend() != "cpu":
            return f"JAX's default device is a {jax.default_backend()}: the JAX kernel runs there"
    if echo is not None and native.needs_build():
        echo(
            "building the native fit kernel with the C++ compiler (once per machine, about "
            f"15 s; cached in {native.cache_dir()})"
        )
    try:
        native.require()
    except native.NativeUnavailableError as e:
        return f"the native kernel is not available: {e}"
    return None


def check_solver(settings: FitSettings, fit_refractive_index: bool, echo=None) -> None:
    """Stop before any pixel is read when `settings.solver` is unknown, or is ``"native"`` and
    the native kernel cannot run this fit: not installed or not buildable here (the reason
    from :func:`silkjax.native.require`) or an option it does not support. Raises
    :class:`~silkjax.pipeline.PipelineError` with one line naming ``--solver``. ``"auto"``
    never stops here (:func:`resolve_solver`). `echo`: told before a first-use build."""
    from silkjax.pipeline.errors import PipelineError

    if settings.solver not in SOLVERS:
        raise PipelineError(
            f"--solver {settings.solver}: expected one of {', '.join(SOLVERS)} (default auto)"
        )
    if settings.solver != "native":
        return
    why = _native_problem(settings, fit_refractive_index, echo=echo)
    if why is not None:
        raise PipelineError(f"--solver native: {why}; use --solver batched or auto")


def resolve_solver(
    settings: FitSettings, fit_refractive_index: bool, resumed: str | None = None, echo=None
) -> tuple[FitSettings, str]:
    """The settings with ``solver="auto"`` replaced by the kernel that runs, and why.

    ``"auto"`` takes ``"native"`` where it can run this fit (the paper's model with a shared β
    and a fixed n, a kernel that builds here) and JAX's default device is the CPU, else
    ``"batched"``; the reason is the second value (``""`` for an explicit ``--solver``).
    `resumed`: the kernel recorded by the unfinished run being resumed, which ``"auto"`` keeps
    where it can, so that a run is resumed with the kernel it was started with. `echo`: told
    before a first-use build of the native kernel."""
    from dataclasses import replace

    if settings.solver != "auto":
        return settings, ""
    if resumed == "batched":
        return replace(settings, solver="batched"), "auto: resuming a run fitted with batched"
    why = _native_problem(settings, fit_refractive_index, auto=True, echo=echo)
    if why is None:
        return replace(settings, solver="native"), "auto: the native kernel covers this fit"
    return replace(settings, solver="batched"), f"auto: {why}"
