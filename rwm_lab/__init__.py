"""rwm-lab: a live-visualization lab for Reflexive World Models (RWM).

Importing the package changes nothing in the process; the entry points call
`rwm_lab.config.process.configure_process()`.
"""

__version__ = "0.1.0"
