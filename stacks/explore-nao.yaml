# Random exploration of the Nao (thesis 5.3.3): what `robograft explore --robot nao` starts.
# The gaze turns the head towards the target at every observation; the chapter 4 adapter
# turns the Nao's observation into the Pioneer's format (rg/nao/obs_as/pioneer), which is
# what the mappers are learned on; the explorer draws Gaussian API commands (forward,
# strafe, turn) on each adapted observation and publishes them as the command.
robot: nao
services:
  - name: recorder
    module: services.recorder
    args: ["--out", "{run_dir}/{robot}.mcap"]
    restart: never   # a new recorder would start the file over: a recorder that ends ends the run
    deadline_s: 10   # a disk that stalls for a few seconds is not a hung recorder (killing it would end the run)
  - name: detector
    module: services.detector
  - name: gaze
    module: services.gaze
  - name: adapter
    module: services.adapter
    args: ["--model", "{adapter}"]
  - name: explorer
    module: services.explorer
    args: ["--seed", "{seed}"]
  - name: simulator
    module: services.simulator
    restart: never   # it owns the episodes: a new one would start the run over
    args: ["--scenarios", "{scenarios}", "--episodes", "{episodes}", "--sim-mode", "{mode}",
           "--await", "head_cmd", "--require", "recorder,detector,gaze,adapter,explorer"]
