"""Backtests: a controller against the simulated room in accelerated time, in one process.

- :mod:`service.backtest.gateway`: the in-memory transport and the site gateway's command rule;
- :mod:`service.backtest.loop`: the minute loop: room, gateway, inputs, ``serve``'s cycle code;
- :mod:`service.backtest.kpi`: the closed-loop figures (docs/backtest-and-experiment.md);
- :mod:`service.backtest.figures`: the plots (the paper's Figures 6 and 7);
- :mod:`service.backtest.catalogue`: the experiment's periods, scenarios, networks, controllers
  and run records;
- :mod:`service.backtest.experiment`: the paper's experiment in one command.
"""
