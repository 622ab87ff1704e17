"""Tests of analysis: the report, its values and headline, paired and ablation tables, animations."""
