"""Run trunk_system.calibrate (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.calibrate import main
raise SystemExit(main())
