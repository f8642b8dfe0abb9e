# The Nao stack: what `robograft up nao` starts, one OS process per service.
# {placeholders} are filled from the command line of `robograft up`; `defaults` below holds
# the value of any that it does not give.
#
# The Pioneer's controller on the Nao's eyes (thesis chapters 4 and 6):
#   simulator -> detector -> gaze -> simulator (the head follows the target, 4.3.2)
#             -> detector -> adapter -> controller -> action_mapper -> simulator
# The adapter turns rg/nao/obs (the Nao's x, y, size, yaw, pitch, time, visible) into
# rg/nao/obs_as/pioneer (what the Pioneer's camera would see at the Nao's place); the
# controller, defined or learned (`robograft up --controller`), is the Pioneer's own and reads only that.
# The action mapper is the modelled baseline (forward -> forward, turn -> turn) or one learned
# from exploration (`--mapper models/mapper-NAME`, thesis chapter 5).
# robograft/pipeline.py composes the same cores in the same order for Pipeline("nao").
robot: nao
defaults:
  mapper: modelled
services:
  - name: recorder
    module: services.recorder
    args: ["--out", "{run_dir}/{robot}.mcap"]
    restart: never   # a new recorder would start the file over: a recorder that ends ends the run
    deadline_s: 10   # a disk that stalls for a few seconds is not a hung recorder (killing it would end the run)
  - name: detector
    module: services.detector
  # Turns the head a tenth of the way to the target each observation (thesis 4.3.2).
  - name: gaze
    module: services.gaze
  # The hand-modelled geometric adapter unless told otherwise: it needs no calibration.
  # `robograft up nao` uses models/adapter-best when it exists (made by `robograft calibrate`
  # then `robograft adapt`) and says so; `robograft swap adapter --robot nao --model
  # models/NAME` replaces it live.
  - name: adapter
    module: services.adapter
    args: ["--model", "geometric"]
    model_arg: --model   # what `robograft swap adapter --model M` sets
  - name: controller
    module: services.controller
    args: ["--behaviour", "{behaviour}", "--policy", "{policy}", "--input", "obs_as/pioneer",
           "--sim-mode", "{mode}"]
    model_arg: --policy
  # `robograft up nao` uses models/mapper-best when it exists and says so (`--mapper modelled`
  # for the baseline); `robograft swap action_mapper --robot nao --model models/mapper-NAME`
  # replaces it live.
  - name: action_mapper
    module: services.action_mapper
    args: ["--model", "{mapper}"]
    model_arg: --model
  # The simulator starts last and waits for the others' liveliness before tick 0; in
  # lockstep it waits for the gaze's head command of each tick as well as the command.
  - name: simulator
    module: services.simulator
    restart: never   # it owns the episodes: a new one would start the run over
    args: ["--scenarios", "{scenarios}", "--episodes", "{episodes}", "--sim-mode", "{mode}",
           "--await", "head_cmd", "--require", "recorder,detector,gaze,adapter,controller,action_mapper"]
