"""The paper's Fig. 1 (slice, reconstruction before and after annealing) and Fig. 2
(A_cal versus A_mea with the fit; before annealing in an inset)."""

from __future__ import annotations

import numpy as np


def plot_figures(
    stack_path, law_path, prefix, results_path=None, voxel_size_um=None, slice_index=None
):
    """Write ``PREFIX_fig1.png`` and ``PREFIX_fig2.png``; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .lawfile import read_law
    from .pipeline import read_results
    from .reconstruction import render_image_model
    from .stack_io import read_stack

    law = read_law(law_path)
    stack = read_stack(stack_path, voxel_size_um=voxel_size_um)
    res = read_results(
        results_path
        or law["provenance"].get("results_file")
        or law_path.replace(".json", "") + ".fit.h5"
    )
    k = stack.shape[0] // 2 if slice_index is None else int(slice_index)
    if not (0 <= k < stack.shape[0]):
        from . import StackError

        raise StackError(f"plot: slice {k} outside [0, {stack.shape[0] - 1}]")
    lv = law["fit_report"]["grey_levels"]
    # the PSF the fit used (estimated from the stack unless given)
    psf = law["fit_report"].get("calibration", {}).get("psf_sigma_um", stack.psf_sigma_um)
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.3))
    imgs = []
    for stage in ("initial", "annealed"):
        m = render_image_model(
            stack.shape,
            stack.voxel_size_um,
            psf,
            res[f"droplets/{stage}_centres_um"],
            res[f"droplets/{stage}_radii_um"],
            lv["background"],
            lv["droplet"],
            supersample=1,
        )
        imgs.append(m[k])
    ext = [0, stack.extent_um[2], stack.extent_um[1], 0]
    panels = [
        (imgs[0], "(a) reconstruction before annealing"),
        (stack.image[k], "(b) confocal slice"),
        (imgs[1], "(c) reconstruction after annealing"),
    ]
    for ax, (im, title) in zip(axes, panels):
        ax.imshow(im, cmap="gray", vmin=0, vmax=255, extent=ext)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (um)")
    axes[0].set_ylabel("y (um)")
    rms = [float(np.sqrt(np.mean((stack.image[k].astype(float) - im) ** 2))) for im in imgs]
    fig.suptitle(
        f"z = {(k + 0.5) * stack.voxel_size_um[0]:.2f} um; rms image - model: "
        f"{rms[0]:.1f} before, {rms[1]:.1f} after annealing (grey levels)",
        fontsize=10,
    )
    fig.tight_layout()
    from . import __version__

    meta = {
        "Software": f"emulsion_fit {__version__}",
        "Description": f"stack={stack_path} law={law_path} slice={k}",
    }
    p1 = f"{prefix}_fig1.png"
    fig.savefig(p1, dpi=120, metadata=meta)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.5, 5))
    sel = res["contacts_after/selected"].astype(bool)
    Am, Ac = res["contacts_after/area_mea_um2"][sel], res["contacts_after/area_cal_um2"][sel]
    pos = Am > 0
    label = f"{sel.sum()} contacts after annealing"
    if (~pos).any():
        label += f" ({(~pos).sum()} with A_mea <= 0 not shown)"
    ax.loglog(Am[pos], Ac[pos], "o", ms=3, alpha=0.6, label=label)
    xs = np.geomspace(Am[pos].min(), Am[pos].max(), 50)
    ax.loglog(
        xs,
        law["area_prefactor"] * xs ** law["area_exponent"],
        "k-",
        label=f"A_cal = {law['area_prefactor']:.2f} A_mea^{law['area_exponent']:.2f}",
    )
    ax.set_xlabel("A_mea (um^2)")
    ax.set_ylabel("A_cal = pi R xi (um^2)")
    ax.legend(loc="lower right", fontsize=8)
    ins = ax.inset_axes([0.12, 0.58, 0.36, 0.36])
    selb = res["contacts_before/selected"].astype(bool)
    Amb, Acb = res["contacts_before/area_mea_um2"], res["contacts_before/area_cal_um2"]
    okb = selb & (Amb > 0) & (Acb > 0)
    ins.loglog(Amb[okb], Acb[okb], ".", ms=2, color="C3")
    ins.set_title("before annealing", fontsize=7)
    ins.tick_params(labelsize=6)
    fig.tight_layout()
    p2 = f"{prefix}_fig2.png"
    fig.savefig(p2, dpi=120, metadata=meta)
    plt.close(fig)
    return [p1, p2]
