"""Evaluation of a run folder: the protocol (``sgtool eval``), renders, reports, reconstruction
and visibility. The metric definitions themselves live in the leaf package :mod:`sgtool.metrics`.
"""
