"""Real hardware behind small typed interfaces: the UR5e, the Opotek laser and its trigger, the Vantage.

Nothing here imports `sim_backends`; the simulated devices implement these same interfaces.
"""
