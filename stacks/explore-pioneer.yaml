# Random exploration of the Pioneer (thesis 5.3.3): what `robograft explore --robot pioneer`
# starts. The explorer draws Gaussian commands in controller-output space and publishes them
# as decisions; the Pioneer's own action mapper (the original conversion) turns them into
# (v, w), as it does for the controller's decisions. Scenarios have task "explore": an
# episode ends when the target is lost, on a crash or at its timeout, never on "success".
robot: pioneer
services:
  - name: recorder
    module: services.recorder
    args: ["--out", "{run_dir}/{robot}.mcap"]
    restart: never   # a new recorder would start the file over: a recorder that ends ends the run
    deadline_s: 10   # a disk that stalls for a few seconds is not a hung recorder (killing it would end the run)
  - name: detector
    module: services.detector
  - name: explorer
    module: services.explorer
    args: ["--seed", "{seed}"]
  - name: action_mapper
    module: services.action_mapper
  - name: simulator
    module: services.simulator
    restart: never   # it owns the episodes: a new one would start the run over
    args: ["--scenarios", "{scenarios}", "--episodes", "{episodes}", "--sim-mode", "{mode}",
           "--require", "recorder,detector,explorer,action_mapper"]
