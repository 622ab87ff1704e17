"""Tests of attnimp_sumo.common: the file contracts and the resume rule."""
