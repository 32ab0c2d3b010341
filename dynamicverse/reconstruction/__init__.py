"""Dynamic bundle adjustment (paper section 3.4, appendix A.2): one module per stage."""
