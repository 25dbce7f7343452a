"""The experiment drivers, above evaluation and training: the paper's experiments
(``reproduce``: Table 1, Table 3, the figures), the scale-diversity study (``scale_diversity``:
Table 3 and Fig. 3 for one model), the premise check of the zoomed pseudo ground truth
(``premise``) and the report of a ``tools/train_zole.py`` run (``zole_report``)."""
