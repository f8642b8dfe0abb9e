"""The studies that go past the thesis: each its own command and its own report, none part of a
chapter's procedure unless that procedure's report says it is (tests/test_layout.py holds the
list). volume, extra_ch3 (chapter 3 at the thesis's data volume, the nets it lacked);
adapt_memory, adapt_wide, ch4_choices (chapter 4's alternatives); envelope (a learned
controller's input ranges); fairscore, bodydefaults (across bodies)."""
