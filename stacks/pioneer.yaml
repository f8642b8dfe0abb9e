# The Pioneer stack: what `robograft up pioneer` starts, one OS process per service.
# {placeholders} are filled from the command line of `robograft up`.
# Supervision (robograft/supervisor.py): a service without `restart` is restarted when it dies
# or hangs (on-failure, 0.1 s backoff doubling, at most 3 restarts a minute), and is hung when
# its heartbeat is silent for `deadline_s` (3 s); `restart: never | on-failure | always` or a
# map {policy, backoff_s, limit, window_s} says otherwise.
robot: pioneer
services:
  - name: recorder
    module: services.recorder
    args: ["--out", "{run_dir}/{robot}.mcap"]
    restart: never   # a new recorder would start the file over: a recorder that ends ends the run
    deadline_s: 10   # a disk that stalls for a few seconds is not a hung recorder (killing it would end the run)
  - name: detector
    module: services.detector
  - name: controller
    module: services.controller
    args: ["--behaviour", "{behaviour}", "--policy", "{policy}", "--sim-mode", "{mode}"]
    model_arg: --policy   # what `robograft swap controller --model M` sets
  - name: action_mapper
    module: services.action_mapper
  # The simulator starts last and waits for the others' liveliness before tick 0.
  - name: simulator
    module: services.simulator
    restart: never   # it owns the episodes: a new one would start the run over
    args: ["--scenarios", "{scenarios}", "--episodes", "{episodes}", "--sim-mode", "{mode}",
           "--require", "recorder,detector,controller,action_mapper"]
