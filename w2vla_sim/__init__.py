"""w2vla_sim: simulators (Meta-World, gym-aloha), expert recording, closed-loop evaluation and the demo."""
