"""Run trunk_system.bench_kinematics (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.bench_kinematics import main
raise SystemExit(main())
