"""Object instances from a semantic Gaussian map: extraction, the objects.json schema,
queries and scoring against ground truth (docs/objects.md)."""
