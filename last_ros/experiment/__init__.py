"""The Table 1 experiment as a library (ROS-free): its plan (what to run, from the settings alone), the job
scheduler that runs it, and the report. `last-experiment` (cli/experiment.py) drives the stages."""
