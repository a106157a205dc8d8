"""The synthetic PairUAV world: procedural campuses (`scene`), a JAX ray caster (`render`), and the
writer of the PairUAV format (`world`), which also rebuilds a building's scene to render any pose."""
