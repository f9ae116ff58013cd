"""The serving components: the data plane both protocols call, the dynamic batcher, the versioned
scene repository, the motion service and the metrics they record. The protocol adapters
(:mod:`nerfgrad.api`) sit above this package and the scene format and engine below it."""
