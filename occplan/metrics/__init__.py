"""Metrics: the published planning protocol, occplan's own plan-quality and occupancy
metrics, the at-fault rule and the closed-loop episode scores, their streaming accumulators,
result tables and the scene bootstrap.

A base layer: it reads trajectories, occupancy and boxes as arrays and depends only on
``occplan.constants`` / ``errors`` / ``geometry`` / ``atomic``, so the world model's
training and the evaluation both score with it.
"""
