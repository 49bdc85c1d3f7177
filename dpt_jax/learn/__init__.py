"""Domain-agnostic learners: replay buffer, Double DQN, BB-alpha BNN, distilled policy, PCA."""
