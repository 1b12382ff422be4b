"""One module per command of the pipeline (build-map, terrain, plan, sweep-weights): each a
function over a :class:`~trailmap.pipeline.context.RunContext` that opens what it reads,
computes the keys, has an executor run the graph and writes the command's outputs."""
