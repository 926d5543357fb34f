"""The driving POMDP that IS-DESPOT* plans in (paper Sec. II; REFERENCE.md sections 2, 3, 8).

:mod:`.belief` (the pedestrians' intentions and speeds), :mod:`.state` (the packed scenario
rows), :mod:`.model` (transition, observation, rewards: the model protocol of
:mod:`planners.model` for the driving task), :mod:`.bounds` (the hand-made bounds: L_tr and
the upper bound of IS-DESPOTp) and :mod:`._kernels` (their compiled numba twins).
"""
