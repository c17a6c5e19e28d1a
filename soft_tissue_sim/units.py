"""The length units that scenes, tool meshes and trajectories may be given in.

``UNITS`` maps each unit's name to its size in metres.
"""

#: unit name -> metres
UNITS = {'m': 1.0, 'cm': 0.01, 'mm': 0.001}
