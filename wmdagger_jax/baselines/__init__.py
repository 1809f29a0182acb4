"""Baselines of the paper's comparison, the library behind their methods (methods/): the DMD-style
single-frame generator (dmd) and classic DAgger with the scripted expert as the human (dagger). The
perfect world model (methods/oracle_wm.py) needs no library of its own: the simulator renders its frames."""
