from harvestd.cli import main

raise SystemExit(main())
