"""Baselines of the paper's comparison: DMD-style single-frame generator (dmd), classic DAgger with the
scripted expert as the human (dagger), and a perfect world model (oracle_wm: the simulator renders
the synthesised recovery frames)."""
