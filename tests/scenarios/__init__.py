"""Tests of sumo_scenarios: families, suites, the importer, densities, network hashes."""
