"""Tests of attnimp_sumo.scoring: ranking metrics, the rules, why a vehicle matters."""
