"""Tracking: detector -> selection -> validity, each replaceable."""
