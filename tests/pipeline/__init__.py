"""Tests of attnimp_sumo.pipeline and the CLI end to end: demo, studies, failure paths."""
