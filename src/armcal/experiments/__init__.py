"""The paper's experiments and their outputs: baselines, compare, tune, the simulation protocol, figures, the HTML report."""
