"""Experiments: every closed-loop run of every command, through one runner and one writer.

- `experiment`: an `Experiment` as plain data (design model, plant, configuration, theta0
  source, loop `Continuous` or `Sampled`, horizon, seed) and its validation;
- `presets`: the experiments of `rmfc paper` (the paper's Section V), `rmfc simulate` and
  `rmfc sampled`;
- `setup`: an arm loaded, derived and configured (`ArmSetup`), and its generated code;
- `runner`: `run(experiment) -> Result`;
- `sampled_loop`: the exported step once per sample period against the CVODES plant;
- `metrics`: summary.json's figures of merit;
- `writer` and `figures`: results.npz, summary.json, run.json, figures, tables.
"""
