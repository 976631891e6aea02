"""Evaluation: the KITTI odometry metric, ATE/RPE, motion-dynamics analysis, plots, tables, CLIs.

The metric modules (:mod:`.kitti_metric`, :mod:`.ate_rpe`, :mod:`.motion`) are pure NumPy/SciPy
and read no files; formats (:mod:`dbvio_runtime.trajectory_io`), figures (:mod:`.plots`,
matplotlib) and tables (:mod:`.tables`) sit at the edges, as in evo.
"""
