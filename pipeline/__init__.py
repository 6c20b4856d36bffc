"""DroneMotion pipeline: stage contract, DAG runner, executors and the ``pipeline`` CLI."""
