"""Argoverse 2 motion-forecasting export of a study (``attnimp export-av2``) and the external-results
contract. Numpy, pandas and pyarrow only: neither torch nor libsumo (the ``av2`` package itself is not
needed to write; the ``[av2]`` extra installs it to read the files back).

- :mod:`attnimp_sumo.av2.scenario`: one project scene -> the rows of an Argoverse 2 scenario Parquet.
- :mod:`attnimp_sumo.av2.maps`: a run's lane table (SUMO's lane shapes and widths) -> an Argoverse 2
  map JSON (``log_map_archive_<id>.json``) around the ego.
- :mod:`attnimp_sumo.av2.export`: a study folder -> every scene and its perturbation sets (remove
  non-causal, remove causal, leave one out), ``index.parquet``, ``labels.parquet`` and a datasheet.

The format and its deviations from Argoverse 2's recordings are in docs/av2.md.
"""
