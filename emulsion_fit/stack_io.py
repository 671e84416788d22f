"""Reading and writing confocal stacks.

Formats
-------
HDF5 (``.h5``/``.hdf5``): dataset ``image`` with shape (z, y, x) and dtype uint8,
attribute ``voxel_size_um`` = [dz, dy, dx] (micrometres), optional attribute
``psf_sigma_um`` = [sz, sy, sx] (Gaussian PSF standard deviations, micrometres).
Ground truth of synthetic stacks lives in the group ``truth/``; the analysis never reads it.

Multipage TIFF (``.tif``/``.tiff``): pages are z slices; the voxel size must be given
by the caller (CLI ``--voxel-size DZ DY DX``).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field

import numpy as np

from . import StackError

#: Plausible voxel sizes of a confocal microscope, micrometres (per axis).
VOXEL_SIZE_RANGE_UM = (0.01, 5.0)
#: Default PSF standard deviations [sz, sy, sx] in micrometres when a stack does not state one
#: (a 1.4 NA oil objective: axial FWHM ~1.2 um, lateral FWHM ~0.4 um).
DEFAULT_PSF_SIGMA_UM = (0.5, 0.17, 0.17)


@dataclass
class Stack:
    """A confocal stack in physical units.

    Attributes
    ----------
    image : ndarray, shape (nz, ny, nx), uint8
        Grey levels.
    voxel_size_um : ndarray, shape (3,)
        [dz, dy, dx] in micrometres.
    psf_sigma_um : ndarray, shape (3,)
        Gaussian PSF standard deviations [sz, sy, sx] in micrometres.
    path : str
        File the stack was read from ("" if made in memory).
    attrs : dict
        Other metadata found in the file (synthesis options, seed, ...).
    """

    image: np.ndarray
    voxel_size_um: np.ndarray
    psf_sigma_um: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_PSF_SIGMA_UM))
    path: str = ""
    attrs: dict = field(default_factory=dict)

    def __post_init__(self):
        self.voxel_size_um = validate_voxel_size(self.voxel_size_um, self.path or "<memory>")
        self.psf_sigma_um = validate_psf_sigma(self.psf_sigma_um, self.path or "<memory>")
        validate_image(self.image, self.path or "<memory>")

    @property
    def shape(self):
        return self.image.shape

    @property
    def extent_um(self):
        """Physical size [Lz, Ly, Lx] of the imaged box, micrometres."""
        return np.asarray(self.image.shape) * self.voxel_size_um

    @property
    def voxel_volume_um3(self):
        return float(np.prod(self.voxel_size_um))


def validate_voxel_size(voxel_size_um, where):
    """Check [dz, dy, dx] in micrometres; raise :class:`StackError` with a one-line message."""
    try:
        v = np.asarray(voxel_size_um, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise StackError(
            f"{where}: voxel_size_um={voxel_size_um!r} is not numeric; "
            "expected three numbers [dz, dy, dx] in micrometres"
        ) from None
    lo, hi = VOXEL_SIZE_RANGE_UM
    if v.size != 3 or not np.all(np.isfinite(v)) or np.any(v < lo) or np.any(v > hi):
        raise StackError(
            f"{where}: voxel_size_um={v.tolist()} must be three finite numbers "
            f"[dz, dy, dx] each in [{lo}, {hi}] micrometres"
        )
    return v


def validate_psf_sigma(psf_sigma_um, where):
    v = np.asarray(psf_sigma_um, dtype=float).reshape(-1)
    if v.size != 3 or not np.all(np.isfinite(v)) or np.any(v <= 0) or np.any(v > 10):
        raise StackError(
            f"{where}: psf_sigma_um={v.tolist()} must be three numbers "
            "[sz, sy, sx] in (0, 10] micrometres"
        )
    return v


def validate_image(image, where):
    if not isinstance(image, np.ndarray) or image.ndim != 3:
        raise StackError(
            f"{where}: image must be a 3-D array (z, y, x); got "
            f"shape {getattr(image, 'shape', None)}"
        )
    if image.dtype != np.uint8:
        raise StackError(
            f"{where}: image dtype is {image.dtype}; expected uint8 (8-bit grey levels)"
        )
    if min(image.shape) < 4:
        raise StackError(
            f"{where}: image shape {image.shape} is too small; need >= 4 voxels per axis"
        )


def read_stack(path, voxel_size_um=None, psf_sigma_um=None):
    """Read a stack from HDF5 or multipage TIFF.

    Parameters
    ----------
    path : str
        ``.h5``/``.hdf5`` or ``.tif``/``.tiff`` file.
    voxel_size_um : sequence of 3 float, optional
        [dz, dy, dx] in micrometres. Required for TIFF; for HDF5 it overrides the attribute.
    psf_sigma_um : sequence of 3 float, optional
        PSF standard deviations; overrides the file's ``psf_sigma_um`` attribute.

    Returns
    -------
    Stack
    """
    if not os.path.exists(path):
        raise StackError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    attrs = {}
    if psf_sigma_um is not None:
        attrs["psf_sigma_um_source"] = "argument"
    if ext in (".h5", ".hdf5"):
        import h5py

        try:
            with h5py.File(path, "r") as f:
                if "image" not in f:
                    raise StackError(f"{path}: no dataset 'image' (expected (z, y, x) uint8)")
                image = f["image"][...]
                if voxel_size_um is None:
                    if "voxel_size_um" not in f["image"].attrs and "voxel_size_um" not in f.attrs:
                        raise StackError(
                            f"{path}: attribute image.voxel_size_um is missing; "
                            "expected [dz, dy, dx] in micrometres"
                        )
                    src = f["image"].attrs if "voxel_size_um" in f["image"].attrs else f.attrs
                    voxel_size_um = src["voxel_size_um"]
                if psf_sigma_um is None:
                    for src in (f["image"].attrs, f.attrs):
                        if "psf_sigma_um" in src:
                            psf_sigma_um = src["psf_sigma_um"]
                            attrs["psf_sigma_um_source"] = "file"
                            break
                for k, v in f.attrs.items():
                    attrs.setdefault(k, v)
        except OSError as exc:
            raise StackError(f"{path}: not a readable HDF5 file ({exc})") from None
    elif ext in (".tif", ".tiff"):
        import tifffile

        image = tifffile.imread(path)
        if voxel_size_um is None:
            raise StackError(f"{path}: TIFF stacks need --voxel-size DZ DY DX (micrometres)")
        if image.ndim == 2:
            image = image[None]
    else:
        raise StackError(f"{path}: unknown extension {ext!r}; expected .h5, .hdf5, .tif or .tiff")
    if psf_sigma_um is None:
        psf_sigma_um = DEFAULT_PSF_SIGMA_UM
        attrs["psf_sigma_um_source"] = "default"
    return Stack(np.ascontiguousarray(image), voxel_size_um, psf_sigma_um, path=path, attrs=attrs)


def write_stack(path, stack, truth=None, attrs=None):
    """Write a stack (and optional ground truth) as gzip-compressed HDF5.

    Parameters
    ----------
    path : str
    stack : Stack
    truth : dict of str -> array or dict, optional
        Stored under group ``truth/``; scalars and strings in ``truth['attrs']``.
    attrs : dict, optional
        File-level provenance (JSON-encoded if not a scalar/string).
    """
    import h5py

    with h5py.File(path, "w") as f:
        d = f.create_dataset(
            "image", data=stack.image, compression="gzip", compression_opts=6, chunks=True
        )
        d.attrs["voxel_size_um"] = np.asarray(stack.voxel_size_um, float)
        d.attrs["psf_sigma_um"] = np.asarray(stack.psf_sigma_um, float)
        d.attrs["axes"] = "zyx"
        for k, v in (attrs or {}).items():
            f.attrs[k] = v if isinstance(v, (int, float, str, np.number)) else json.dumps(v)
        if truth is not None:
            g = f.create_group("truth")
            for k, v in truth.items():
                if k == "attrs":
                    for ak, av in v.items():
                        g.attrs[ak] = (
                            av if isinstance(av, (int, float, str, np.number)) else json.dumps(av)
                        )
                else:
                    g.create_dataset(k, data=np.asarray(v), compression="gzip")


def read_truth(path):
    """Read the ``truth/`` group of a synthetic stack (for scoring only)."""
    import h5py

    with h5py.File(path, "r") as f:
        if "truth" not in f:
            raise StackError(f"{path}: no group 'truth/' (not a synthetic stack); cannot score")
        g = f["truth"]
        out = {k: g[k][...] for k in g.keys()}
        out["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()}
    return out


def file_sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
