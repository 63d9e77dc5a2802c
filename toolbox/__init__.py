"""Physics of the drill string: parameters, CasADi models, simulation, metrics, export."""
