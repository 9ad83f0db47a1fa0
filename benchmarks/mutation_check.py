"""Mutation check: do the tests fail when the kernels are broken?

Each mutation is a small deliberate break of one kernel (drop G, flip a sign, swap two values,
ignore V in the shader, ignore the adaptation option, ...): an exact text replacement in one or
more files. The committed tree (``git archive HEAD``) is unpacked once into a temporary folder;
for each mutation the replacement is applied there, a targeted subset of the test suite is run
against that copy (``PYTHONPATH`` puts the copy first, so ``import silkjax`` is the mutated one;
the repository's own files are never touched), and the file is restored. A mutation is *killed*
when its tests fail, *survived* when they pass. The unmutated copy is run first on the union of
all the subsets: it must pass, or the kill count would mean nothing.

The list includes the seven findings of issue 19 (``finding`` 1-7). Not in the default test run:

    .venv/bin/python benchmarks/mutation_check.py [--only NAME ...] [--list]

Writes ``benchmarks/results/mutation_check.json`` and prints a table. CPU heavy (tens of
minutes on 2 cores): each subset starts a fresh interpreter and compiles its kernels.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass, field

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PYTHON = os.path.join(REPO, ".venv", "bin", "python")

REF = "tests/test_reflectance_reference.py"
GPU = "tests/test_render_gpu_views.py"
ADAPT = "tests/test_adaptation_reference.py"
SHIFT = "tests/test_shift_reference.py"
METRICS = "tests/test_metrics_reference.py"


@dataclass
class Mutation:
    name: str
    what: str
    edits: list[tuple[str, str, str]]  # (file, old text, new text); old must occur exactly once
    tests: list[str]  # pytest arguments (files, node ids, -k expressions)
    finding: int | None = None  # issue 19's finding it stands for
    env: dict = field(default_factory=dict)
    hide_mitsuba: bool = False


MUTATIONS = [
    # --- finding 1: the V-cavity term
    Mutation(
        "drop-G",
        "G/cosθr replaced by 1/cosθr (no shadowing) in the fit's specular factor",
        [
            (
                "silkjax/reflectance.py",
                "g_over_cr = jnp.minimum(jnp.minimum(1.0 / cr, k), k * ci / cr)",
                "g_over_cr = 1.0 / cr",
            )
        ],
        [REF, "-k", "v_cavity or band_reflectance"],
        finding=1,
    ),
    Mutation(
        "drop-G-seen-by-the-fit",
        "the same break, against the fit's recovery from independently made observations",
        [
            (
                "silkjax/reflectance.py",
                "g_over_cr = jnp.minimum(jnp.minimum(1.0 / cr, k), k * ci / cr)",
                "g_over_cr = 1.0 / cr",
            )
        ],
        ["tests/test_fit_reference.py", "-k", "gaussian"],
        finding=1,
    ),
    Mutation(
        "G-light-term-dropped",
        "the V-cavity min() forgets its light term 2(N·H)(N·L)/(V·H)",
        [
            (
                "silkjax/reflectance.py",
                "g_over_cr = jnp.minimum(jnp.minimum(1.0 / cr, k), k * ci / cr)",
                "g_over_cr = jnp.minimum(1.0 / cr, k)",
            )
        ],
        [REF, "-k", "v_cavity or band_reflectance"],
        finding=1,
    ),
    # --- finding 2: the shader
    Mutation(
        "shader-ignores-V",
        "the fragment shader shades every pixel as if seen along the normal",
        [
            (
                "silkjax/viewer.py",
                "color = vec4(shade(uv, texture(normals, uv).xyz, L, V), 1.0);",
                "color = vec4(shade(uv, texture(normals, uv).xyz, L, vec3(0.0, 0.0, 1.0)), 1.0);",
            )
        ],
        [GPU, "-k", "views_and_lights and gaussian"],
        finding=2,
    ),
    Mutation(
        "shader-beckmann-no-cos4",
        "the shader's Beckmann branch drops 1/cos⁴φ",
        [
            (
                "silkjax/viewer.py",
                "D = exp(-t / m2) / (PI * m2) / (c * c * c * c);",
                "D = exp(-t / m2) / (PI * m2);",
            )
        ],
        [GPU, "-k", "views_and_lights and beckmann"],
        finding=2,
    ),
    Mutation(
        "shader-ggx-cos-not-squared",
        "the shader's GGX branch uses cos φ for cos²φ",
        [
            (
                "silkjax/viewer.py",
                "float q = c * c * (m2 - 1.0) + 1.0;",
                "float q = c * (m2 - 1.0) + 1.0;",
            )
        ],
        [GPU, "-k", "views_and_lights and ggx"],
        finding=2,
    ),
    Mutation(
        "shader-basis-swapped",
        "the GPU renderer uploads the basis coefficients in reverse order (two bands swapped)",
        [("silkjax/viewer.py", "pad[..., :Nb] = c", "pad[..., :Nb] = c[..., ::-1]")],
        [GPU, "-k", "views_and_lights and gaussian"],
    ),
    Mutation(
        "mesh-drape-flat-normal",
        "the cloth mesh ignores the drape's tilt of the normal",
        [
            (
                "silkjax/viewer.py",
                "Ns = normalize(cross(T, vec3(0.0, 1.0, 0.0)));",
                "Ns = vec3(0.0, 0.0, 1.0);",
            )
        ],
        [GPU, "-k", "cloth"],
        finding=7,
    ),
    # --- finding 3: the paper's default and Smith, with and without Mitsuba
    Mutation(
        "gaussian-D-width",
        "the paper's Gaussian facet distribution exp(−(φ/μ)²) becomes exp(−φ²/(2μ²))",
        [("silkjax/reflectance.py", "D = jnp.exp(-t / m2)\n", "D = jnp.exp(-t / (2.0 * m2))\n")],
        [REF, "-k", "distribution or band_reflectance or paper_default"],
        finding=3,
    ),
    Mutation(
        "smith-silently-v-cavity",
        "shadowing='smith' silently computes the V-cavity G (Mitsuba hidden: the test that "
        "catches it must run without it)",
        [
            (
                "silkjax/reflectance.py",
                'if shadowing == "v-cavity":',
                'if shadowing in ("v-cavity", "smith"):',
            )
        ],
        [REF, "-k", "smith"],
        finding=3,
        hide_mitsuba=True,
    ),
    Mutation(
        "smith-ggx-lambda",
        "Smith GGX G1 with μ·tan² for (μ·tan)²",
        [
            (
                "silkjax/reflectance.py",
                "g = 2.0 / (1.0 + jnp.sqrt(1.0 + (mu * tan) ** 2))",
                "g = 2.0 / (1.0 + jnp.sqrt(1.0 + mu * tan**2))",
            )
        ],
        [REF, "-k", "smith"],
    ),
    Mutation(
        "beckmann-cos3",
        "Beckmann's parameter-free factor 1/cos⁴φ becomes 1/cos³φ",
        [("silkjax/reflectance.py", "f = 1.0 / (c * c * c * c)", "f = 1.0 / (c * c * c)")],
        [REF, "-k", "distribution or band_reflectance"],
    ),
    Mutation(
        "ggx-q-not-squared",
        "GGX D loses the square of its denominator",
        [("silkjax/reflectance.py", "D = m2 / (math.pi * q * q)", "D = m2 / (math.pi * q)")],
        [REF, "-k", "distribution or band_reflectance"],
    ),
    Mutation(
        "fresnel-sign",
        "a sign flipped inside the Fresnel factor's second term",
        [
            (
                "silkjax/reflectance.py",
                "b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)",
                "b = (c * (g - c) - 1.0) / (c * (g + c) + 1.0)",
            )
        ],
        [REF, "-k", "v_cavity or band_reflectance"],
    ),
    # --- the model family of silkjax.models (issue 13)
    Mutation(
        "sheen-charlie-exponent",
        "the Charlie sheen distribution uses sin^(2/r) for sin^(1/r)",
        [
            (
                "silkjax/models/_base.py",
                "s2 ** (0.5 / r) / (2.0 * math.pi)",
                "s2 ** (1.0 / r) / (2.0 * math.pi)",
            )
        ],
        ["tests/test_models_reference.py", "-k", "sheen"],
    ),
    Mutation(
        "anisotropic-axes-swapped",
        "the anisotropic lobe is wide along the fibre instead of across it",
        [
            (
                "silkjax/models/anisotropic.py",
                "ax, ay = alpha, alpha * elongation",
                "ax, ay = alpha * elongation, alpha",
            )
        ],
        ["tests/test_models_reference.py", "-k", "anisotropic"],
    ),
    # --- finding 4: the adaptation option
    Mutation(
        "adaptation-option-ignored",
        "chromatic_adaptation_matrix always uses CAT02, whatever `transform` says",
        [
            (
                "silkjax/colorimetry.py",
                'm = jnp.asarray(_BRADFORD if transform == "bradford" else _CAT02, dtype=src.dtype)',
                "m = jnp.asarray(_CAT02, dtype=src.dtype)",
            )
        ],
        [ADAPT, "-k", "coloured_patches"],
        finding=4,
    ),
    Mutation(
        "viewing-display-conditions-ignored",
        "the appearance mapping inverts under the scene's conditions instead of the display's",
        [
            (
                "silkjax/render.py",
                "x, w, scene, jnp.asarray(DISPLAY_WHITE, x.dtype), display, model=appearance_model",
                "x, w, scene, jnp.asarray(DISPLAY_WHITE, x.dtype), scene, model=appearance_model",
            )
        ],
        [ADAPT, "-k", "viewing and cam16"],
        finding=7,
    ),
    # --- finding 5: the SUV threshold
    Mutation(
        "chroma-min-zero",
        "CHROMA_MIN = 0: SUV photometric stereo everywhere, grey pixels included",
        [("silkjax/pipeline/normals.py", "CHROMA_MIN = 0.125", "CHROMA_MIN = 0.0")],
        ["tests/test_chroma_threshold.py"],
        finding=5,
    ),
    Mutation(
        "chroma-min-high",
        "CHROMA_MIN = 0.45: SUV never used (the held-out DiLiGenT objects do not notice; the "
        "synthetic data it was chosen on do)",
        [("silkjax/pipeline/normals.py", "CHROMA_MIN = 0.125", "CHROMA_MIN = 0.45")],
        ["tests/test_chroma_threshold.py"],
        finding=5,
    ),
    # --- finding 6: shift signs
    Mutation(
        "translate-sign",
        "translate moves by −shift",
        [
            (
                "silkjax/preprocess.py",
                "y = jnp.arange(H, dtype=s.dtype)[:, None] - s[0]",
                "y = jnp.arange(H, dtype=s.dtype)[:, None] + s[0]",
            ),
            (
                "silkjax/preprocess.py",
                "x = jnp.arange(W, dtype=s.dtype)[None, :] - s[1]",
                "x = jnp.arange(W, dtype=s.dtype)[None, :] + s[1]",
            ),
        ],
        [SHIFT, "-k", "not pipeline"],
        finding=6,
    ),
    Mutation(
        "translate-and-estimate-sign",
        "translate and estimate_shift both flipped (consistent with each other: the case the "
        "old tests could not see)",
        [
            (
                "silkjax/preprocess.py",
                "y = jnp.arange(H, dtype=s.dtype)[:, None] - s[0]",
                "y = jnp.arange(H, dtype=s.dtype)[:, None] + s[0]",
            ),
            (
                "silkjax/preprocess.py",
                "x = jnp.arange(W, dtype=s.dtype)[None, :] - s[1]",
                "x = jnp.arange(W, dtype=s.dtype)[None, :] + s[1]",
            ),
            ("silkjax/preprocess.py", "R = fb * jnp.conj(fa)", "R = fa * jnp.conj(fb)"),
        ],
        [SHIFT, "-k", "not pipeline"],
        finding=6,
    ),
    Mutation(
        "pipeline-correction-sign",
        "the pipeline's --align translates the comb shot by +shift instead of −shift",
        [
            (
                "silkjax/pipeline/tiles.py",
                "preprocess.translate(jnp.asarray(v), jnp.asarray(-shift))",
                "preprocess.translate(jnp.asarray(v), jnp.asarray(shift))",
            ),
            (
                "silkjax/pipeline/tiles.py",
                "preprocess.translate(jnp.asarray(ok, jnp.float32), jnp.asarray(-shift))",
                "preprocess.translate(jnp.asarray(ok, jnp.float32), jnp.asarray(shift))",
            ),
        ],
        [SHIFT, "-k", "pipeline"],
        finding=6,
    ),
    # --- finding 7: metrics that were only checked against themselves
    Mutation(
        "delta-e-white-ignores-illuminant",
        "spectral.delta_e00 takes the D65 white whatever the illuminant",
        [
            (
                "silkjax/spectral.py",
                "white = colorimetry.white_xyz(e, cm)",
                'white = colorimetry.white_xyz(colorimetry.illuminant("D65"), cm)',
            )
        ],
        [METRICS, "-k", "delta_e00"],
        finding=7,
    ),
    Mutation(
        "rmse-n-minus-1",
        "rmse divides by W − 1",
        [
            (
                "silkjax/spectral.py",
                "return jnp.sqrt(jnp.mean(d**2, axis=-1))",
                "return jnp.sqrt(jnp.sum(d**2, axis=-1) / (d.shape[-1] - 1))",
            )
        ],
        [METRICS, "-k", "rmse"],
        finding=7,
    ),
    Mutation(
        "loo-delta-e-median",
        "the calibration reports the median LOO ΔE00 as its mean",
        [
            (
                "silkjax/spectral.py",
                "loo_delta_e=jnp.mean(delta_e00(pred, R, d65)),",
                "loo_delta_e=jnp.median(delta_e00(pred, R, d65)),",
            )
        ],
        [METRICS, "-k", "loo"],
        finding=7,
    ),
    Mutation(
        "ball-radius-2pct",
        "the chrome ball's radius is taken 2 % too large",
        [
            (
                "silkjax/photometric.py",
                "nx, ny = (hx - cx) / r, -(hy - cy) / r",
                "nx, ny = (hx - cx) / (1.02 * r), -(hy - cy) / (1.02 * r)",
            )
        ],
        ["tests/test_photometric.py", "-k", "uw_chrome_ball"],
        finding=7,
    ),
    Mutation(
        "ball-radius-minus-2pct",
        "the chrome ball's radius is taken 2 % too small",
        [
            (
                "silkjax/photometric.py",
                "nx, ny = (hx - cx) / r, -(hy - cy) / r",
                "nx, ny = (hx - cx) / (0.98 * r), -(hy - cy) / (0.98 * r)",
            )
        ],
        ["tests/test_photometric.py", "-k", "uw_chrome_ball"],
        finding=7,
    ),
]


def unpack_head(dest: str) -> None:
    """The committed tree (HEAD) into `dest`: others' uncommitted edits are not included."""
    arc = os.path.join(dest, "..", "head.tar")
    subprocess.run(["git", "-C", REPO, "archive", "--format=tar", "-o", arc, "HEAD"], check=True)
    with tarfile.open(arc) as t:
        t.extractall(dest, filter="data")
    os.remove(arc)


def run_tests(copy: str, args: list[str], *, hide_mitsuba: bool, timeout: float) -> tuple[int, str]:
    paths = [copy]
    if hide_mitsuba:
        paths.insert(0, os.path.join(copy, "..", "no_mitsuba"))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env.setdefault("SILKJAX_DATA", os.path.join(os.path.dirname(REPO), "shared", "data"))
    cmd = [PYTHON, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *args]
    try:
        r = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return -1, "timeout"
    tail = (r.stdout + r.stderr).strip().splitlines()
    return r.returncode, tail[-1] if tail else ""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--only", nargs="*", help="run only these mutations (names)")
    p.add_argument("--list", action="store_true", help="list the mutations and exit")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per test run")
    p.add_argument("--skip-baseline", action="store_true")
    a = p.parse_args()
    muts = [m for m in MUTATIONS if not a.only or m.name in a.only]
    if a.list:
        for m in MUTATIONS:
            print(f"{m.name:36s} finding {m.finding or '-'}: {m.what}")
        return 0
    tmp = tempfile.mkdtemp(prefix="silkjax-mutation-")
    copy = os.path.join(tmp, "repo")
    os.makedirs(copy)
    os.makedirs(os.path.join(tmp, "no_mitsuba"))
    with open(os.path.join(tmp, "no_mitsuba", "mitsuba.py"), "w") as f:
        f.write('raise ModuleNotFoundError("mitsuba hidden by benchmarks/mutation_check.py")\n')
    results: dict = {"mutations": []}
    try:
        unpack_head(copy)
        check = subprocess.run(
            [PYTHON, "-c", "import silkjax; print(silkjax.__file__)"],
            cwd=copy,
            env={**os.environ, "PYTHONPATH": copy},
            capture_output=True,
            text=True,
        ).stdout.strip()
        if not check.startswith(copy):
            print(f"the copy is not what Python imports ({check}); stopping", file=sys.stderr)
            return 1
        # every edit must apply to the committed tree
        for m in muts:
            for file, old, _ in m.edits:
                with open(os.path.join(copy, file), encoding="utf-8") as f:
                    n = f.read().count(old)
                if n != 1:
                    print(f"{m.name}: {file} has the text {n} times (expected 1): {old!r}")
                    return 1
        if not a.skip_baseline:
            # the unmutated code must pass every file the subsets draw on (one run each way)
            t0 = time.time()
            files = sorted({t for m in muts for t in m.tests if t.startswith("tests/")})
            files = [
                f if f != "tests/test_photometric.py" else f + "::test_uw_chrome_ball_lights"
                for f in files
            ]
            runs = [(files, False)]
            if any(m.hide_mitsuba for m in muts):
                runs.append(([REF], True))
            bad = []
            for args, hide in runs:
                rc, tail = run_tests(copy, args, hide_mitsuba=hide, timeout=3 * a.timeout)
                print(f"baseline {'(Mitsuba hidden) ' if hide else ''}{args}: {tail}", flush=True)
                if rc != 0:
                    bad.append((args, tail))
            results["baseline"] = {"passed": not bad, "failures": bad, "s": time.time() - t0}
            if bad:
                print("the unmutated copy fails: stopping", file=sys.stderr)
                return 1
        for m in muts:
            saved = {}
            for file, old, new in m.edits:
                path = os.path.join(copy, file)
                if path not in saved:
                    with open(path, encoding="utf-8") as f:
                        saved[path] = f.read()
                with open(path, encoding="utf-8") as f:
                    text = f.read()
                with open(path, "w", encoding="utf-8") as f:
                    f.write(text.replace(old, new))
            t0 = time.time()
            rc, tail = run_tests(copy, m.tests, hide_mitsuba=m.hide_mitsuba, timeout=a.timeout)
            dt = time.time() - t0
            for path, text in saved.items():
                with open(path, "w", encoding="utf-8") as f:
                    f.write(text)
            status = "killed" if rc != 0 else "survived"
            results["mutations"].append(
                dict(
                    name=m.name,
                    what=m.what,
                    finding=m.finding,
                    tests=m.tests,
                    status=status,
                    returncode=rc,
                    summary=tail,
                    seconds=round(dt, 1),
                )
            )
            print(f"{status:9s} {m.name:36s} ({dt:5.0f} s) {tail}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    ms = results["mutations"]
    killed = sum(r["status"] == "killed" for r in ms)
    results["killed"], results["total"] = killed, len(ms)
    results["kill_rate"] = killed / len(ms) if ms else 0.0
    print(f"\nkilled {killed} of {len(ms)} mutations ({100 * results['kill_rate']:.0f} %)")
    for f in range(1, 8):
        rs = [r for r in ms if r["finding"] == f]
        if rs:
            print(f"  finding {f}: " + ", ".join(f"{r['name']} {r['status']}" for r in rs))
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _results import write_results

    print("written:", write_results("mutation_check", results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
