"""``livemap experiment NAME [--quick]``: the control-plane figures of the paper's evaluation regenerated in the
simulator (``tools.sim``), each as ``OUT/NAME.png`` and ``OUT/NAME.csv`` (and ``OUT/NAME.json``: every run's
summary). ``docs/experiments.md`` lists them with what they show and how long they take."""

from tools.experiments.figures import EXPERIMENTS, FULL, QUICK, Scale, run_experiment

__all__ = ["EXPERIMENTS", "FULL", "QUICK", "Scale", "run_experiment"]
