"""Control: reference trajectories, the rehabilitation robot, reflex laws (equations and neural)
and the reflex loop around them. Imports the simulation layer (observations), never an experiment."""
