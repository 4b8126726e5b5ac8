"""The live browser lab (`rwm-lab serve`): a viser page over a running Session.

`serve(scene, host, port, ...)` is the entry point; `geometry` turns MuJoCo geoms into viser
nodes, `runner` is the paced loop thread, `app` wires the page.
"""

from rwm_lab.panel.app import LabApp, serve

__all__ = ["LabApp", "serve"]
