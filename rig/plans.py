"""An example capture plan for the simulated rig: what ``silkjax capture --example DIR`` writes
(and the tests use). Its frames cover what ``silkjax fit`` needs: darks, a white reference, a
chart, 12 mirrored-ball and photometric-stereo lights, and goniometric views whose half vectors
sweep ±36° in planes of incidence every 22.5° (the turntable), at a half angle of 25°."""

from __future__ import annotations

import os

__all__ = ["write_example_plan"]


def _toml(v) -> str:
    from silkjax.io.capture import _toml as t

    return t(v)


def write_example_plan(
    folder: str,
    *,
    size: int = 64,
    weave: str = "satin",
    seed: int = 0,
    half_angle: float = 25.0,
    half_vectors: tuple[float, ...] = (-36, -24, -12, 0, 12, 24, 36),
    turntable: tuple[float, ...] = (0, 22.5, 45, 67.5, 90, 112.5, 135, 157.5),
) -> str:
    """Write ``plan.toml`` with its chart reference and ball mask into `folder` (new or
    empty); returns the plan's path."""
    from silkjax.io.synthetic import SimulationOptions, SyntheticScene

    if os.path.exists(folder) and os.listdir(folder):
        raise FileExistsError(f"{folder}: exists and is not empty")
    os.makedirs(folder, exist_ok=True)
    scene = SyntheticScene(SimulationOptions(size, size, weave=weave, seed=seed))
    m = scene.manifest()
    scene.write_static_files(folder, truth=False)
    lines = [
        "# A capture plan for silkjax capture (docs/capture-format.md, 'Capture plans').",
        "# Arm angles are signed degrees from the sample normal in the arms' plane; the turntable",
        "# turns the sample about its normal. [simulation] is read only with --simulate.",
        'schema = "silkjax.plan/1"',
        "",
        "[simulation]",
        f"size = {size}",
        f'weave = "{weave}"',
        f"seed = {seed}",
        "",
        "[rig]",
        'axes = "XYZ"',
        'light_arm = "X"',
        'camera_arm = "Y"',
        'turntable = "Z"',
        'filter = "servo"',
        "filter_open = 0",
        "filter_comb = 1000",
        "min_separation = 8.0",
        "home = true",
        "tolerance = 0.01",
        "[rig.settings]",
        '"22" = 1  # homing enabled',
        '"20" = 1  # soft limits',
        "[rig.zero]  # machine position of angle 0 (docs/rig.md): arms home at +90, turntable at +180",
        "X = -90.0",
        "Y = -90.0",
        "Z = -180.0",
        "",
        "[camera]",
        f"bands = {_toml(m['camera']['bands'])}",
        "saturation = 0.98",
        f"exposure = {{ open = {scene.exposure['open']!r}, comb = {scene.exposure['comb']!r} }}",
        "",
    ]
    for table in ("sample", "illuminant", "white", "chart", "ball", "geometry"):
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml(v)}" for k, v in m[table].items()]
        lines.append("")
    groups = [
        ("dark", {"count": 2, "prompt": "Cap the lens for the dark frames"}),
        ("white", {"light": 20, "camera": 0, "prompt": "Put the white reference on the stage"}),
        ("chart", {"light": 45, "camera": 0, "prompt": "Put the colour chart on the stage"}),
        (
            "ball",
            {
                "positions": [[35 if i % 2 == 0 else 55, 0, -180 + 30 * i] for i in range(12)],
                "prompt": "Put the mirrored ball on the stage",
            },
        ),
        (
            "ps",
            {
                "positions": [[35 if i % 2 == 0 else 55, 0, -180 + 30 * i] for i in range(12)],
                "prompt": "Mount the silk sample",
            },
        ),
        (
            "sample",
            {
                "positions": [
                    [h + half_angle, h - half_angle, t] for t in turntable for h in half_vectors
                ]
            },
        ),
    ]
    for kind, g in groups:
        lines.append("[[frames]]")
        lines.append(f'kind = "{kind}"')
        lines += [f"{k} = {_toml(v)}" for k, v in g.items()]
        lines.append("")
    path = os.path.join(folder, "plan.toml")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path
