"""The top layer: one module per ``lapsim`` sub-command, and the papers' reproductions.

Each command is a row of :data:`COMMANDS`: its name, the module that implements it, the names of that
module's argument adder and handler, and its help texts. :mod:`lapsim.cli` builds the parser from this
table, importing each module only when the parser is built, so ``lapsim --help`` stays cheap. Nothing
below this layer imports it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Command:
    name: str
    module: str
    help: str
    description: str
    add: str = "add_arguments"
    run: str | None = "run"      # None: the adder sets ``func`` itself (sub-sub-commands)

    def functions(self):
        mod = importlib.import_module(self.module)
        return getattr(mod, self.add), (getattr(mod, self.run) if self.run else None)


COMMANDS: tuple[Command, ...] = (
    Command("scenes", "lapsim.commands.scenes",
            "list the scenes with robot, DOF, actuators, bodies and timestep",
            "Build every scene headless and print its robot, actuated DOF, actuators, bodies and physics timestep."),
    Command("record", "lapsim.commands.record", "record a demonstration set headless",
            "Perform a task with a scripted, human-like synthetic subject and record the demonstrations into a set "
            "(one .npz per demonstration and a manifest.json). A set interrupted (Ctrl-C, a kill) keeps every "
            "finished demonstration; rerunning the same command resumes it."),
    Command("import", "lapsim.commands.import_logs",
            "turn an external kinematic log (CSV) into a demonstration set",
            "Import CSV kinematic logs (one file per demonstration) into a demonstration set, as a mapping file "
            "(JSON, see demos/README.md) says which columns are the joints, tip positions, orientations and "
            "grippers of which arm. NaN gaps are interpolated and reported.",
            add="add_import_arguments", run="run_import"),
    Command("teleop", "lapsim.commands.teleop", "record demonstrations by hand in MuJoCo's viewer",
            "Open the task scene in MuJoCo's viewer and drive the instruments with the keyboard, a gamepad or a "
            "SpaceMouse (Cartesian tip motion in the endoscope's view through the IK, jaw, clutch, arm switch, "
            "motion scaling 3:1); F9 starts a run, F12 saves it into the set (with its raw input log), F10 "
            "discards it. --replay-input RUN.json re-drives a saved run headless, byte for byte."),
    Command("learn", "lapsim.commands.learn",
            "fit a model (gmr, keypoints, average, recognizer) and write a report",
            "Fit a model on a demonstration set; write the model (plain npz), a JSON report, PNG figures "
            "(--figures) and the generalized trajectory as CSV (--trajectory-csv).",
            add="add_learn_arguments", run="run_learn"),
    Command("reproduce", "lapsim.commands.reproduce",
            "regenerate a paper's table beside the paper's own numbers",
            "Rebuild a paper's experiment on the shipped demonstration sets and print our figures beside the "
            "paper's: gmm-table (GMM/GMR paper, Tables 1-2), keypoints (key-point paper, Fig. 4/5 and Table 1), "
            "hmc-table (HMC paper, Table III).", run=None),
    Command("replay", "lapsim.commands.replay",
            "replay a learned trajectory headless and report task success",
            "Replay learned models (GMR joint trajectories, averaged Cartesian motions through IK, key-point "
            "trajectories) headless in a task scene; the task's own physics check judges success, over perturbed "
            "initial conditions.", add="add_replay_arguments", run="run_replay"),
    Command("export", "lapsim.commands.export",
            "write a demonstration set as a LeRobot or robomimic dataset",
            "Play every demonstration of a set through the task's gymnasium environment and write the "
            "observations, actions, rewards and episode ends as a LeRobot dataset (v3.0: parquet data, meta/ JSON "
            "and parquet) or a robomimic HDF5 file (data/demo_N/{obs,next_obs,actions,rewards,dones}, env_args "
            "naming the gymnasium id). Needs pyarrow / h5py: pip install 'lapsim[export]'."),
    Command("review", "lapsim.commands.review",
            "write a Rerun recording (.rrd) of a demonstration set, a model or a scene",
            "Write a Rerun recording for review in the Rerun viewer: the 3-D scene over time, tool-tip paths, "
            "joint and tip time series, subtasks and events; learned models (GMM components, GMR mean and band, "
            "averaged motions, recognizer theta). PATH is a demonstration set folder, a model file or a scene "
            "name. The file is checked with 'rerun rrd verify'.",
            add="add_review_arguments", run="run_review"),
    Command("assess", "lapsim.commands.assess",
            "score trainee runs against a reference set of expert runs",
            "Objective skill assessment: standard metrics (time, path length, economy of motion, speed, "
            "normalised jerk, idle time, clutch, bimanual dexterity, jaw, events) per run and per subtask, "
            "the DTW distance to the reference runs and the Mahalanobis deviation from a GMR of them, each "
            "standardised against the reference's leave-one-out spread, combined into one score (0 +- 1 for an "
            "expert like the reference, higher is worse) and a grade. See docs/assessment.md."),
    Command("bench", "lapsim.commands.bench", "measure speed; prints a table and writes JSON",
            "Benchmarks. 'sim': steps/s and real-time factor of every scene, idle and with the instruments in "
            "contact with tissue or props, beside bare MuJoCo instruments. 'record': recording throughput per "
            "task. 'learn': time per stage of the learning pipelines beside peer libraries."),
    Command("demo", "lapsim.commands.demo", "the main job, end to end on the shipped defaults",
            "The main job: loads the four tasks' shipped demonstration sets (recording any that are missing), "
            "learns every method (gmr, keypoints, average, tpgmm) on every task, replays each closed loop on "
            "perturbed scenes with its open-loop baseline on the same scenes, writes the models, one figure and one "
            ".rrd recording per task and summary.json into the output folder, and prints the table of success "
            "rates (--papers: the papers' tables too).", add="add_demo_arguments", run="run_demo"),
)

__all__ = ["COMMANDS", "Command"]
