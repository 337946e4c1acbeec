"""Tree Policy Planning: contingency planning with learned behaviour models.

Import is kept light: heavy dependencies (torch, commonroad, highway-env) load only where used.
"""

__version__ = "0.1.0"
