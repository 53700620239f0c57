"""Host-side simulators (the JSBSim air-combat env)."""
