"""minmpc: mixed-initiative real-time NMPC for a human-piloted quadrotor.

The shared numerical roles live here (model, RTI OCP, pilot emulators); the
controller daemon's roles in :mod:`minmpc.service`, the simulator's in
:mod:`minmpc.sim`, wire and log schemas in :mod:`minmpc.proto`.
"""

__version__ = "0.1.0"
