"""Grid physics shared by the controller and the simulated plant: the network model built
from a site file and its AC load flow. Neutral ground: it imports neither controller
internals nor drivers, so the plant can run the same physics without reaching into the
controller (and, with ``--plant-mismatch``, a perturbed copy of it)."""
