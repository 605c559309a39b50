"""The paper's tables: how ikml computes Table 4 (learned predictors, `ikml.tables.table4`) and
Table 5 (methods, `ikml.tables.table5`), and the paper's own numbers (`ikml.tables.paper`)."""
