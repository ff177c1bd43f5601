"""An index directory's parts, each owning its files: the layout and writer lock
(``directory``), the metadata database (``store``, over ``guarded_sqlite``), the stored
features (``features_store``), the vocabulary (``vocabulary``), the histogram encodings
(``bovw``), the vector checkpoint (``vectors`` over ``vector_index``'s FAISS structures) and,
over the last three, the first stage kept current for one engine (``first_stage``)."""
