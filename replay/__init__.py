"""Offline replay of recorded runs through the same Estimator/Verifier handlers as the live
services (`selfcal_core.calibrate`). Filled in with the MCAP recorder."""
