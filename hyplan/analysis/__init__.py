"""Measurements of trained networks and agents (not agents themselves).

:mod:`.acceptance`: the acceptance figures of a trained network (driving rates, lane-entry
speed, the critic's r(V, G) and its MC-dropout probe, which ``hyplan calibrate`` collects);
:mod:`.validate`: a shipped network's greedy agent on a stratified sample, its critic scored.
"""
