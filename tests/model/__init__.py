"""Tests of attnimp_sumo.model: the predictor, training, importance, the supervised scorer."""
