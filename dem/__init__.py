"""dem: discrete-element simulation of the jamming transition of emulsions and grains.

Architecture, in the order a run goes through it: ``scene`` (TOML in, validated) ->
``packing`` (radii, random gas) -> ``laws`` (contact laws) -> ``engine`` (state, neighbour
list, numba kernels in ``_kernels``) -> ``protocol`` (compress, relax, steadiness) ->
``measure`` (stress, pressure, coordination number, ...) -> ``io`` (HDF5) -> ``cli``.
"""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("jamming")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+source"

from .laws import ContactLaw, emulsion, hertz_mindlin, linear, read_law_file  # noqa: E402
from .scene import Scene, SceneError, load_scene, parse_scene  # noqa: E402

__all__ = [
    "ContactLaw",
    "hertz_mindlin",
    "linear",
    "emulsion",
    "read_law_file",
    "Scene",
    "SceneError",
    "load_scene",
    "parse_scene",
    "__version__",
]
