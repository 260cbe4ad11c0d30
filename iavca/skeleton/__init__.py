"""The OpenSim side of iavca: the only package that imports ``opensim``."""
