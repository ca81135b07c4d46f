"""The paper's reproduction: the simulated SLAM box (``slambox``) and simulated runs
(``simulation``), the experiments of Sect. 4 and 5 as functions that return numbers
(``experiments``), the tables and figures (``report``), and the paper's own numbers,
for comparison only (``reference``)."""
