# No open-vocabulary features (the map's features stay None; class-agnostic evaluation only).
enabled: false
