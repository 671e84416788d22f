"""emulsion_fit: confocal stacks of compressed emulsions to a measured force law.

The flow follows Zhang & Makse, PRE 72, 011301 (2005), Sec. II B:
stack I/O -> droplet detection -> contact facets -> sphere reconstruction ->
Monte Carlo annealing -> errors-in-variables fit of A_cal = a A_mea^b -> law file.
"""

try:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as _version

    try:
        __version__ = _version("jamming")
    except PackageNotFoundError:  # running from a source tree without install
        __version__ = "0.1.0+unknown"
except ImportError:  # pragma: no cover
    __version__ = "0.1.0+unknown"


class StackError(ValueError):
    """A stack, option or intermediate result that the pipeline refuses to use.

    The message is a single line naming the file, the field and the allowed range.
    """


from .lawfile import law_from_fit, read_law, validate_law, write_law  # noqa: E402
from .stack_io import Stack, read_stack, write_stack  # noqa: E402

__all__ = [
    "__version__",
    "StackError",
    "Stack",
    "read_stack",
    "write_stack",
    "write_law",
    "read_law",
    "validate_law",
    "law_from_fit",
]
