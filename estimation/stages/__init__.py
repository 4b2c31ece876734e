"""The estimator's stages (estimation.estimator runs them in this order), one job each:

- faces: main faces and their occluders from V (paper §3.2–3.4)         — stages.faces
- joins: the join search inside the work budget (§3.5)                 — stages.joins
- confirm: each join's V from the forward model; which reproduce V      — stages.confirm
- fillers: facets the light never reaches, placed and relaxed on V       — stages.fillers
- order on V: simulated annealing when the occluders pin no good join   — stages.anneal
- refine: least squares on lengths and normals (estimation.refine)      — stages.refine

``stages.common`` holds what several of them share (noise of a sample, residuals, which profile
facet carries which face).
"""
