"""Cross-camera registration: homographies between cameras (``homography``), the registration run over a store
(``run``), aligned patch pairs (``pairs``)."""
