"""The helpers behind ``notebooks/``: ``toy`` (the grid-world shielding example of section III-B, Figures 2-3) and
``viz`` (the safeguard's feasible set and Jacobians, the toy's plots, training curves from progress.csv)."""
