// SessionHistory (episode/session_history.h): the bounded memory of expired and ended session
// ids behind the "expired" / "has ended" messages.
#include "episode/session_history.h"

#include <gtest/gtest.h>

#include <string>

namespace vla::episode {
namespace {

using Fate = SessionHistory::Fate;

TEST(SessionHistoryTest, RemembersFateAndOwner) {
  SessionHistory h(4);
  EXPECT_EQ(h.Find("a"), nullptr);
  h.Remember("a", Fate::kExpired, "alice");
  h.Remember("b", Fate::kEnded, "bob");
  ASSERT_NE(h.Find("a"), nullptr);
  EXPECT_EQ(h.Find("a")->fate, Fate::kExpired);
  EXPECT_EQ(h.Find("a")->owner, "alice");
  ASSERT_NE(h.Find("b"), nullptr);
  EXPECT_EQ(h.Find("b")->fate, Fate::kEnded);
  EXPECT_EQ(h.Find("b")->owner, "bob");
  EXPECT_EQ(h.size(), 2u);
}

TEST(SessionHistoryTest, ForgetsTheOldestBeyondItsCapacity) {
  SessionHistory h(3);
  for (int i = 0; i < 10; ++i) h.Remember("s" + std::to_string(i), Fate::kEnded, "");
  EXPECT_EQ(h.size(), 3u);
  for (int i = 0; i < 7; ++i) EXPECT_EQ(h.Find("s" + std::to_string(i)), nullptr) << i;
  for (int i = 7; i < 10; ++i) EXPECT_NE(h.Find("s" + std::to_string(i)), nullptr) << i;
}

TEST(SessionHistoryTest, RememberingAnIdAgainMakesItTheNewestWithItsNewFate) {
  SessionHistory h(2);
  h.Remember("a", Fate::kExpired, "x");
  h.Remember("b", Fate::kExpired, "x");
  h.Remember("a", Fate::kEnded, "y");  // "a" is now newer than "b"
  h.Remember("c", Fate::kEnded, "x");  // evicts "b"
  EXPECT_EQ(h.size(), 2u);
  EXPECT_EQ(h.Find("b"), nullptr);
  ASSERT_NE(h.Find("a"), nullptr);
  EXPECT_EQ(h.Find("a")->fate, Fate::kEnded);
  EXPECT_EQ(h.Find("a")->owner, "y");
  EXPECT_NE(h.Find("c"), nullptr);
}

TEST(SessionHistoryTest, ForgetAndZeroCapacity) {
  SessionHistory h(2);
  h.Remember("a", Fate::kEnded, "");
  h.Forget("a");
  h.Forget("never");
  EXPECT_EQ(h.Find("a"), nullptr);
  EXPECT_EQ(h.size(), 0u);
  SessionHistory none(0);
  none.Remember("a", Fate::kEnded, "");
  EXPECT_EQ(none.Find("a"), nullptr);
  EXPECT_EQ(none.size(), 0u);
}

}  // namespace
}  // namespace vla::episode
