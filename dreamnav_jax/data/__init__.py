"""What the models read: images at model size (`images`), SIFT features once per image (`features`),
and the grain pipeline of pairs (`loader`) that both stages train on."""
