"""The paper's didactic example (section 3.2, Figure 2): IRvS on the four-goal room, for eta_inv = 0 and 5.

`trainer reproduce didactic` generates the dataset, trains IRvS, rolls out 200 episodes from the start region
for each setting, draws the Figure 2 panels (policy over the room, p(G | s0), joint over (action angle, G)) and
rewrites docs/results/didactic.md with the measured numbers.

p(G | s0) and the joint are computed exactly from the model on a grid: p(a, G | s0) is proportional to
exp(-E(s0, a, G)) over the normalised box, tilted by exp(eta_inv * G); marginals are sums over the grid.

The modules, each one job, importing only down this list: `configuration` (the settings and `DidacticConfig`; no
torch), `plots` (the panels and the learning curve), `protocol` (the run), `report` (the page from
`templates/didactic.md`).
"""
