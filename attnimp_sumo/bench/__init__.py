"""The benchmarks behind ``attnimp bench``: each measures against a baseline in the same run and prints
ratios; timings are never asserted in tests. One module per benchmark (``register(subparsers)`` adds its
command line, which ``attnimp_sumo.cli.bench`` collects); each stays on one side of the split.
"""
