"""Reference data and reference models: readers, synthetic corpus, p_conf, encoder, bundle."""
