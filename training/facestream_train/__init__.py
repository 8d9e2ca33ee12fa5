"""facestream's model side: the paper's network, features, corpus, training, export."""
