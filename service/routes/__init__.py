"""HTTP routes, one module per group; each gets what it needs through ``Depends`` (deps.py)."""
