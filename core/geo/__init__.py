"""Geodesy and geometry: frames and CRSs, the GPS fit, the ground, envelope volumes."""
