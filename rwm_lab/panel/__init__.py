"""The live browser lab (`rwm-lab serve`): a viser page over a running Session.

`serve(scene, host, port, ...)` is the entry point and `app.LabApp` assembles the page from its
components: `controls` (Simulation, Controller), `view` (the 3D scene, View), `perturbation`,
`demo` (the after-effect demo), `recording`, `density`, `gauge` (Theorem 1) and `plots` (Live
plots), on `page` (what they share), `charts` (uPlot charts), `geometry` (MuJoCo geoms as viser
nodes) and `runner` (the paced loop thread); `scenes` swaps sessions built by the preflight,
`security` binds the server and refuses other pages' WebSockets.
"""

from rwm_lab.panel.app import LabApp, serve

__all__ = ["LabApp", "serve"]
