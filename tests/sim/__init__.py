"""Tests of attnimp_sumo.sim: the session, the recorder, counterfactual branches, the runner, cosim, export-branch."""
