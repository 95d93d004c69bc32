"""CLI command modules; each exposes ``register(app)`` and imports heavy code lazily."""
