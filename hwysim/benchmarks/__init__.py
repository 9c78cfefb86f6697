"""Measurement code: every figure `hwysim bench` reports, and the stand-alone timing tools beside it.

    suite           run_benchmarks: the whole `hwysim bench` (one JSON object of keys)
    workloads       the collection job and the small planner fixture, measured quietly and contended
    contended       the same workloads beside a busy process, and two collection shards side by side
    raster          lane-ID images per second on one core
    gym             the Gymnasium environments' step rates (needs the `gym` extra)
    viz             the share of a rollout's time that a Rerun recording costs
    training        the planner's loader and optimiser-step throughput
    conv_timing     every convolution of the planner's image encoder, timed (python -m)
    flops           parameters and forward FLOPs per variant and preset (python -m)
    compare_speed   hwysim's vector env against EnvPool and highway-env (python -m)
    gpu_throughput  the planner's training throughput on a GPU (python -m)

Nothing in the library imports this package; it imports the library.
"""
