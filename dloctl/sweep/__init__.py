"""Experiment batteries and their reports (paper section V).

``dloctl sweep`` (:mod:`dloctl.sweep.cli`) runs a battery (``conf/battery/*.yaml``) as one Hydra
multirun; ``dloctl report`` (:mod:`dloctl.sweep.report_cli`) builds tables and figures from the run
directories alone.
"""
