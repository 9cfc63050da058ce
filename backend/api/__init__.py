"""HTTP routers: the clinical resources (one module per resource) and the engine (engine.py)."""
