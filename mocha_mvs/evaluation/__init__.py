"""Evaluation: the official DTU point-cloud evaluation (``dtu``) and image-space metrics.

Import the submodules directly, e.g. ``from mocha_mvs.evaluation.dtu import evaluate_scan``; this
package imports nothing itself so that each evaluator keeps its own dependencies.
"""
