import { api, EP, requireLogin, say } from "./api.js";

const form = document.getElementById("password-form");
const msg = document.getElementById("password-msg");
const submit = document.getElementById("password-submit");

// Attached at once, before the login is known: a form submitted natively would put the
// passwords in the URL (history, access log).  The button waits for the login.
form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  if (submit.disabled) return;
  const oldPw = form["old-password"].value, newPw = form["new-password"].value;
  if (newPw !== form["new-password-2"].value) { say(msg, "The two new passwords differ.", "err"); return; }
  if (newPw === oldPw) { say(msg, "The new password is the current one.", "err"); return; }
  say(msg, "Changing…");
  try {
    await api(EP.password, { method: "POST", body: { old_password: oldPw, new_password: newPw } });
    sessionStorage.removeItem("mns_csrf");
    location.replace("/login?changed=1");
  } catch (e) {
    if (e.status === 401) {  // this login no longer stands (expired, ended): log in again
      location.replace("/login?next=" + encodeURIComponent("/password"));
      return;
    }
    const words = e.code === "wrong_password" ? "The current password is wrong."
      : e.status === 429 ? e.message : "Could not change the password: " + e.message;
    say(msg, words, "err");
    form["old-password"].value = "";
    form["old-password"].focus();
  }
});

async function main() {
  submit.disabled = true;
  const me = await requireLogin();
  document.getElementById("user-name").textContent = me.name;
  form.username.value = me.name;  // for the browser's password manager
  submit.disabled = false;
}

main().catch((e) => { say(msg, "Could not load the page: " + e.message, "err"); });
