from fleet_controller.cli import main

raise SystemExit(main())
