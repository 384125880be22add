"""fallmace: a JAX batch trainer that teaches humanoid robots to fall safely (Kumar, Ha & Liu, IROS 2017).

Layers, lowest first: paper/config/infra, model, planning, learning, body, experiment, evaluation, apps; deploy
stands apart (numpy only). README.md lists the modules.
"""
