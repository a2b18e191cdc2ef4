"""Estimators on the canonical table: calibration of Δψ and V_f, ocean current, model fit.

Knows no file formats; takes pandas tables from `replay.logs` and uses `sim` for fitting.
"""
