"""Tests of attnimp_sumo.scenes: scenes, lane graphs, datasets, branch datasets, model inputs."""
