"""Evaluation: alignment (``align``), tables (``tables``) and figures (``plots``).

The evo-equivalent metrics, the pycolmap comparison and the GTSAM baseline are issue 5.
"""
