# Solve the chunks one after another in this process.
_target_: ikml.batch.engines.LocalEngine
