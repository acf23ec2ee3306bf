"""Pose graphs: the graph, the robust LM solver, initialisation, g2o reading and writing."""
