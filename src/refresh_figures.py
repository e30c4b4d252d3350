"""Run trunk_system.figures (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.figures import main
raise SystemExit(main())
