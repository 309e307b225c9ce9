"""The app wing: the commands that compose the other wings (the main job, `nerdf-train` with
its size search, which exports and times candidates). It sits above bench in the import contract
(pyproject [tool.importlinter]), so it imports every wing it composes directly; nothing in nerdf
calls its own commands through a subprocess or PATH."""
