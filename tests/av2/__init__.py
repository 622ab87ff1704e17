"""Tests of attnimp_sumo.av2 and attnimp_sumo.api: the Argoverse 2 export, external models, robustness."""
