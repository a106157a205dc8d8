"""The synthetic PairUAV world: procedural scenes (`scene`), a JAX renderer (`render`), the writer (`world`)."""
