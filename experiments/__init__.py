"""The built-in experiments of safe_pilco: one TOML file per experiment, shipped in the wheel as
the package ``safe_pilco_experiments`` (read by :func:`safe_pilco.experiment.config.list_experiments`
and :func:`~safe_pilco.experiment.config.load_experiment`)."""
