"""Review: log readers, comparison with the simulation, the viewer."""
