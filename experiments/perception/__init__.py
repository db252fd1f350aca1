"""Multi-robot localization (paper section V): SVBP vs PBP against Gibbs ground-truth marginals, scored by MMD.

Modules: `problem` (seeded instance generator and its factor graph), `gibbs` (Metropolis-within-Gibbs ground
truth, cached per instance), `mmd` (unbiased MMD^2 with the median-heuristic RBF kernel), `sweep` (resumable runs
of every method over clutter levels and particle counts), `figures` (plots and the summary table) and `cli`
(`steinswarm perception`).
"""
