"""Scripts that make the paper figures from run directories.

``make_all.py RUNS_FOLDER --out DIR`` makes every figure the runs in a folder support (the same as
``safe-pilco figures RUNS_FOLDER --out DIR``); one script per figure makes just that one:

==========================  ==============================================================
``learning_curves.py``      realised cost per episode over seeds, with the prediction
``prediction.py``           long-term prediction of one learned episode vs realised
``trajectories.py``         x–y trajectories among obstacles with the predicted 2σ ellipses
``safety_performance.py``   Safe-PILCO (``--safe``) vs PILCO (``--unsafe``) over seeds
``calibration.py``          reliability diagram of the predicted violation probabilities
``rejections.py``           candidate risks, rejected candidates and λ over the iterations
``model_check.py``          GP one-step predictions of the held-out last episode
``sweep_summary.py``        a sweep's ``summary.csv``: median and IQR per grid cell
==========================  ==============================================================

Each script has its own command line and calls its figure function from
:mod:`safe_pilco.plotting` (one module per figure in :mod:`safe_pilco.plotting.figures`), which
is where the drawing code lives so that ``safe-pilco figures`` works from an installed wheel (see
that package's docstring). Run them as ``python paper_figs/NAME.py ...`` or
``python -m paper_figs.NAME ...`` (``--help`` lists the options).
"""
