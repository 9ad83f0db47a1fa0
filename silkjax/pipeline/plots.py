"""Figures people would rather look at than read (matplotlib, Agg backend)."""

from __future__ import annotations

import numpy as np


def needle_map(
    path: str, normal_map: np.ndarray, mask: np.ndarray, *, step: int | None = None, title: str = ""
) -> None:
    """Needle map (the source paper's Fig. 7): the normals' x–y projection drawn as short
    segments on a grid over the mask, on top of the shaded normal map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    H, W = mask.shape
    step = step or max(4, min(H, W) // 40)
    ys, xs = np.mgrid[step // 2 : H : step, step // 2 : W : step]
    keep = mask[ys, xs]
    n = normal_map[ys, xs]
    fig, ax = plt.subplots(figsize=(7, 7 * H / W))
    ax.imshow(np.where(mask[..., None], (normal_map + 1) / 2, 1.0), alpha=0.45)
    L = 0.9 * step
    # rows run down the image while the normals' y points up
    ax.quiver(
        xs[keep],
        ys[keep],
        n[keep, 0] * L,
        -n[keep, 1] * L,
        angles="xy",
        scale_units="xy",
        scale=1,
        width=0.0035,
        headwidth=0,
        headlength=0,
        headaxislength=0,
        color="k",
    )
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_axis_off()
    ax.set_title(title or "needle map (normals projected on the image plane)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
