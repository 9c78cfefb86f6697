"""The decorators of the simulator's hot-path kernels, and the entry of a compiled kernel.

`hot_kernel` = `njit(cache=True, _nrt=False)`; `inlined_kernel` the same, inlined into its callers. Without
the numba runtime, a call passes its array arguments without atomic reference counting, which is most of the
cost of a short kernel called per vehicle (the leader search runs at less than half the time per vehicle this
way; `hwysim bench` key sim_vehicle_updates_per_s). Such a kernel must not allocate (no np.empty, no array
results); views and scalars are fine. Kernels that allocate, and the entry points called from Python, use
plain `njit(cache=True)`.
"""
from numba import njit


def hot_kernel(function):
    return njit(cache=True, _nrt=False)(function)


def inlined_kernel(function):
    """`hot_kernel` inlined into its callers by numba (at its IR, `inline="always"`), where LLVM left the call
    out of line and the call cost more than inlining does:
    - the kernels that take the SimParams NamedTuple and run once per environment and step or per lane-change
      decision (step_env, accelerate_all, travel_assist_step, decide_lane_change). numba passes a NamedTuple
      by value, so every call copied SimParams' 55 fields (vector env 1.08-1.10x, one-step calls 1.10-1.11x);
      step_env's own parts decide_lane_changes and end_step are inlined functions so that the kernel table's
      stages (hwysim/benchmarks/stages.py) call the step's code (step_batch's machine code is the same as with
      them written out in step_env);
    - the rule measures' helpers inside hwysim.rules.rules_step_env, each called once per step or per
      vehicle near the ego (the rules 0.72-0.75x the time, the vector env 1.02-1.04x);
    - MOBIL's accelerations and gaps inside lane_change_incentive (vehicle_idm, european_idm, gap_between,
      nearer_leader: one-step calls 1.04x).
    Measured A/B on docs/results/performance-log.md. Not for the stages that take only arrays: inlining the leader
    sweep, the motion, the sort and the collision walk into step_env as well made the step slower (0.96x), and
    so did rules_step_env itself inlined into the decision kernel and the leader and follower walks inlined
    into MOBIL (0.97-1.00x); the observation's pose helpers and mobil_target_lane gained nothing."""
    return njit(cache=True, _nrt=False, inline="always")(function)


def entry_point(dispatcher, args: tuple):
    """The machine-code entry of the numba `dispatcher` for the types of `args` (compiled, or loaded from the
    cache, if need be; nothing is run). Calling it skips the dispatcher's typing of every argument on every
    call, about 15 us for the step's arguments (most of it the SimParams NamedTuple, which numba types field
    by field): a whole step of a few environments, 7 % of a step of 64 x 51 vehicles. Arguments of other types
    than `args` are refused by the entry (TypeError), never reinterpreted."""
    signature = tuple(dispatcher.typeof_pyval(a) for a in args)
    return dispatcher.compile(signature)


class EntryCache:
    """entry_point of one dispatcher, kept while the objects that fix its arguments' types stay the same.

    `owners`: the objects whose identity fixes the types (a simulator's state, road tables and parameters);
    replacing any of them, as a test or a benchmark may, makes the next call look the entry up again. Under
    NUMBA_DISABLE_JIT=1 the "dispatcher" is the plain Python function, which is called as it is."""

    def __init__(self, dispatcher):
        self.dispatcher = dispatcher
        self.owners: tuple = ()
        self.entry = None if hasattr(dispatcher, "typeof_pyval") else dispatcher  # plain Python: no lookup

    def __call__(self, owners: tuple, args: tuple):
        if self.entry is self.dispatcher:
            return self.dispatcher(*args)
        if self.entry is None or len(owners) != len(self.owners) or \
                any(a is not b for a, b in zip(owners, self.owners)):
            self.entry = entry_point(self.dispatcher, args)
            self.owners = owners
        return self.entry(*args)



# Threading layer of the prange kernels: numba's default (OpenMP where numba has it). OpenMP is several times
# faster than the workqueue layer on a quiet machine (`hwysim bench` key collect_samples_per_s), but when another
# process holds a core, every OpenMP parallel region waits for the descheduled thread. So the rollout loop
# chooses the thread count by measured speed (hwysim/cpu.py; key collect_samples_per_s_contended_fraction).
