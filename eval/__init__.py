"""Evaluation, above the front end and the scale module: association, alignment and
metrics equal to evo's (``metrics``, ``align``), scale metrics (``scale_metrics``), the
results rows every table uses (``scale_results``), front-end accuracy (``frontend``),
file-level entry points (``io``), the run report (``run_report``), tables (``tables``)
and figures (``plots``); the paper's experiments and tables in ``eval.paper``."""
