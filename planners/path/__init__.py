"""The ego's path: prediction, costmap and weighted hybrid A* (paper Alg. 1, MABP and
PathPlanner).

:mod:`.prediction` and :mod:`.autobots` (exo-agent trajectory prediction), :mod:`.costmap`,
:mod:`.hybrid_astar` with :mod:`.motion_primitives`, :mod:`.dubins` and
:mod:`.astar_heuristic`, and :mod:`.planner` (hybrid A* with path reuse between decisions).
"""
