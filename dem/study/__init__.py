"""The study layer: study files, the runner (one compression per series, packings branched
off it, phi_c by bisection), the verdict of each packing and the study's index table."""

from .index import packing_row, verdict_of
from .runner import run_study
from .studyfile import load_study, parse_study

__all__ = ["load_study", "parse_study", "run_study", "packing_row", "verdict_of"]
