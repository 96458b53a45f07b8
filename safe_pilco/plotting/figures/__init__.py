"""The built-in figures, one module per figure (the module is named as ``--only`` names it).

==========================  =================================================================
module                      figure function
==========================  =================================================================
``learning_curves``         :func:`~.learning_curves.learning_curves`
``prediction``              :func:`~.prediction.long_term_prediction`
``trajectories``            :func:`~.trajectories.trajectories`
``safety_performance``      :func:`~.safety_performance.safety_performance`
``calibration``             :func:`~.calibration.risk_calibration`
``rejections``              :func:`~.rejections.rejections`
``model_check``             :func:`~.model_check.model_check`
==========================  =================================================================

Why the figure code lives here and ``paper_figs/NAME.py`` is a script that calls it, rather than
the other way round: ``safe-pilco figures`` must work from an installed wheel, so the code it runs
has to be inside the package. Shipping ``paper_figs/`` as package data instead would mean importing
code from data files (by path, outside the import system), two names for one module, and figure
functions that type checkers, ``python -m`` and the documentation cannot find. So the package
holds the figures (importable, tested, shipped), and each ``paper_figs/NAME.py`` is a short script
in the repository: its own command line (inputs, ``--episode`` where the figure has one), a call to
the figure function and the files it writes.

Each figure function reads one or more run directories (:class:`~safe_pilco.plotting.runs.Run`,
or paths) and returns a :class:`~safe_pilco.plotting.style.FigureResult`: the figure and the
arrays it draws. This package does not re-export the functions (a function named like its module
would hide the module); import them from :mod:`safe_pilco.plotting`.
"""
