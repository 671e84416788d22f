"""Analysis of run files: fits, micromechanics, figures, report."""
