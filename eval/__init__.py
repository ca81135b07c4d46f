"""Evaluation: association, alignment and metrics equal to evo's (``metrics``, ``align``),
tables (``tables``) and figures (``plots``).

The pycolmap comparison, the GTSAM baseline and ``paper tables`` are issue 5's remaining parts.
"""
