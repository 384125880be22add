"""Exported policies run as a robot runs them, in CPU MuJoCo (float64) with numpy alone (no JAX): the sim-to-sim
step before hardware (docs/deploy.md)."""
